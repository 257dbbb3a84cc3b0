"""What the runner says about a run: the live figures, whether it completed (the rule of
the module doc), the recording's check, and launch.json."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from ..model import TARGET_ID
from .base import (
    EXIT_DISRUPTED,
    EXIT_INCOMPLETE,
    EXIT_OK,
    EXIT_RESTARTED,
    MIN_ESTIMATED,
    RECORD,
    signal_name,
)
from .stop import Stopper


def _int(x: object) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None


@dataclass
class Verdict:
    """How a run ended: status and reason (launch.json), exit status, the last line."""

    status: str  # "completed" | "incomplete"
    reason: str
    code: int
    disrupted: dict | None = None  # what disrupted the estimates (None: nothing)
    line: str = ""  # printed last on stderr ("" for a clean completion)


def disruption(fusion: dict, summary: dict | None) -> dict | None:
    """What disrupted a run's estimates, from fusion's health (`disrupted`: epochs it
    predicted or degraded for anything but a missing receiver; `clock.ahead`: samples
    ahead of its clock) and the summary's status counts (predicted epochs); None when
    nothing did. Samples ahead of the clock that fusion held or dropped are named but
    disrupt nothing by themselves."""
    summary = summary or {}
    fusion = {**(summary.get("fusion") or {}), **fusion}  # the runner's reply is the newer
    flag = fusion.get("disrupted")
    epochs = _int(flag) if _int(flag) is not None else (1 if flag is True else 0)
    counts = summary.get("status_counts") or {}
    predicted = _int(counts.get("predicted")) or 0
    clock = fusion.get("clock")
    ahead = clock.get("ahead") if isinstance(clock, dict) else None
    ahead = {k: v for k, v in ahead.items() if _int(v)} if isinstance(ahead, dict) else {}
    if not (epochs or predicted or ahead):
        return None
    return {"epochs": epochs, "predicted": predicted, "ahead": ahead,
            "estimates": bool(epochs or predicted)}


def disruption_text(d: dict) -> str:
    parts = []
    if d["epochs"]:
        parts.append(f"fusion counts {d['epochs']} epochs disrupted")
    if d["predicted"]:
        parts.append(f"{d['predicted']} epochs only predicted")
    if d["ahead"]:
        parts.append("samples ahead of fusion's clock: " + ", ".join(
            f"{v} {k}" for k, v in sorted(d["ahead"].items())))
    return "; ".join(parts)


class Reporter(Stopper):
    def stats(self) -> dict:
        """What the live display shows (a snapshot; cheap)."""
        est = dict(self.estimates)
        statuses = [e.status for e in est.values()]
        st = self.fusion_status
        error = rng = lat = None
        target = self.truth.get(TARGET_ID, {})
        for j in sorted(est, reverse=True)[:3]:
            if j in target:
                error = math.dist(est[j].position, target[j])
                break
        last = max(target, default=None)
        if last is not None:
            rs = [math.dist(t[last], target[last]) for m, t in self.truth.items()
                  if m != TARGET_ID and last in t]
            rng = min(rs) if rs else None
        if est:
            lats = sorted(e.latency_s for e in est.values())
            lat = lats[len(lats) // 2] * 1e3
        k, n = self.ready_count()
        now = time.time()
        return {"phase": self.phase, "run": self.run_id, "epochs": self.epochs,
                "epoch": self.current_epoch(), "estimated": len(est),
                "degraded": statuses.count("degraded"), "predicted": statuses.count("predicted"),
                "late": st.get("late", 0), "error_m": error, "range_m": rng,
                "latency_ms_p50": lat, "ready": k, "services": n,
                "elapsed_s": now - (self.t_start or now), "restarts": sum(
                    c.restarts for c in self.children.values()),
                "warnings": len(self.warnings)}

    def progress(self) -> str:
        """One plain line of the figures (logs, pipes)."""
        s = self.stats()
        return (f"epochs estimated {s['estimated']}/{self.epochs}  degraded {s['degraded']}  "
                f"predicted {s['predicted']}  late samples {s['late']}")

    def _last_estimate_trusted(self) -> bool:
        """The last epoch's estimate is in, and fusion's own counters say it made it (a
        single Estimate on the wire, forged in an insecure run, proves nothing)."""
        if self.epochs - 1 not in self.estimates:
            return False
        if not self.fusion_status and self.session is None:
            return True  # nothing to cross-check with (no session: a unit test)

        def made_it(st: dict) -> bool:
            last = _int(st.get("last_epoch"))
            return last is not None and last >= self.epochs - 1

        if made_it(self.fusion_status):
            return True
        return self.session is not None and made_it(self.query_fusion())

    def estimated(self) -> int:
        """Epochs estimated: the runner's count, capped by fusion's own where it is known."""
        n = len([j for j in self.estimates if 0 <= j < self.epochs])
        k = _int(self.fusion_status.get("estimated"))
        if k is None:
            return n
        # a restarted fusion counts its own estimates, plus the epochs its predecessor
        # estimated up to the track it resumed from
        inh = _int(self.fusion_status.get("inherited", 0))
        if inh is not None and inh > 0:
            k += inh
        return min(n, k)

    def incomplete(self) -> str:
        """"" when the run completed, else the reason (one line)."""
        if self.stop.is_set():
            return (f"stopped by {signal_name(self.stop_signal or 15)} at epoch "
                    f"{self.current_epoch()} of {self.epochs}")
        if self._stopping_fatal:
            return self._stopping_fatal
        n = self.estimated()
        finished = self.target_finished()
        end = time.time() + 1.0  # its "done" may trail its last emission by a moment
        while not finished and self.alive("target") and time.time() < end:
            time.sleep(0.1)
            finished = self.target_finished()
        if not finished:
            proc = self.children["target"].proc
            return (f"the target did not emit all {self.epochs} epochs (exit status "
                    f"{None if proc is None else proc.poll()})")
        if not self._last_estimate_trusted():
            return f"no estimate of the last epoch ({self.epochs - 1}) was published"
        if n < MIN_ESTIMATED * self.epochs:
            return (f"only {n} of {self.epochs} epochs estimated "
                    f"(< {MIN_ESTIMATED:.0%})")
        return ""

    def check_recording(self, summary: dict | None) -> str:
        """After shutdown: "" when the recording holds every estimated epoch, else why not."""
        if summary is None:
            return "no summary.json was written (the recorder did not finish)"
        got = summary.get("epochs_estimated")
        n = self.estimated()
        if isinstance(got, int) and got < n:
            return (f"the recording is missing {n - got} epochs (it holds {got} of the "
                    f"{n} estimated)")
        return ""

    def summary(self) -> dict | None:
        path = self.run_dir / "summary.json"
        if not path.exists():
            return None
        try:
            out: dict = json.loads(path.read_text())
            return out
        except json.JSONDecodeError:
            return None

    def recorder_died(self) -> bool:
        return any(i.get("process") == "recorder" and i.get("kind") == "died"
                   for i in self.incidents)

    def recover_recording(self) -> list[str]:
        """After a killed recorder (or a missing summary): repair the .rrd and rebuild
        summary.json from it. Returns what was done, one note per step."""
        rrd = self.run_dir / f"{self.run_id}.rrd"
        if not rrd.exists():
            return [f"no recording at {rrd}"]
        notes = [recover_recording(self.run_dir)]
        for n in notes:
            self.say("launch", n)
        return notes

    def verdict(self, summary: dict | None) -> Verdict:
        """The run's verdict after shutdown (exit statuses: the module doc of cli.py)."""
        reason = self.failure
        if not reason and self.t_ready is not None:
            reason = self.check_recording(summary)
        if reason:
            return Verdict("incomplete", reason, EXIT_INCOMPLETE, None,
                           f"run incomplete: {reason}")
        dis = disruption(self.fusion_status, summary)
        restarted = any(i.get("kind") == "died" for i in self.incidents)
        if dis is not None and dis["estimates"]:
            text = disruption_text(dis)
            return Verdict("completed", f"estimates disrupted: {text}", EXIT_DISRUPTED, dis,
                           f"run completed, but its estimates were disrupted: {text} (see "
                           f"{self.run_dir / RECORD})")
        note = "" if dis is None else f" (note: {disruption_text(dis)})"
        if restarted:
            return Verdict("completed", "", EXIT_RESTARTED, dis,
                           "run completed, but services died and were restarted (see "
                           f"{self.run_dir / RECORD}){note}")
        return Verdict("completed", "", EXIT_OK, dis, f"run completed{note}" if note else "")

    def record(self, status: str, reason: str = "", exit_status: int | None = None,
               argv: list[str] | None = None, disrupted: dict | None = None) -> dict:
        """launch.json: the runner's own account of the run (the catalogue reads it)."""

        def rel(t: float | None) -> float | None:
            return None if t is None or self.t_start is None else round(t - self.t_start, 3)

        return {
            "run": self.run_id, "scenario": self.sc.name, "scenario_arg": self.scenario_arg,
            "estimator": self.estimator, "epochs": self.epochs, "speed": self.speed,
            "overrides": self.overrides, "secure": self.secure_dir is not None,
            "secure_mode": self.secure_mode, "anchors_per_process": self.anchors_per_process,
            "processes": len(self.children), "capture_radius": self.sc.navigation.capture_radius,
            "epoch_interval_s": self.sc.epoch_interval,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(
                self.t_start or self.t_created)),
            "status": status, "reason": reason, "exit_status": exit_status,
            "startup_s": rel(self.t_ready), "first_estimate_s": rel(self.t_first_estimate),
            "clock_start_s": rel(self.t_clock), "epochs_estimated": self.estimated(),
            "restarts": {c.name: c.restarts for c in self.children.values() if c.restarts},
            "incidents": self.incidents, "warnings": self.warnings,
            "disrupted": disrupted, "start_timeout_s": self.start_timeout,
            "liveness": self.liveness_figures(),
            "start_cpu_s": {c.name: c.start_cpu_s for c in self.children.values()
                            if c.start_cpu_s is not None},
            "start_mode": self.start_mode, "argv": argv,
        }

    def liveness_figures(self) -> dict:
        """The longest time between two health answers while running, per service (the
        measure of the liveness deadline's margin) and the worst."""
        gaps = {k: round(v, 3) for k, v in sorted(self.longest_gap.items())}
        worst = max(gaps, key=lambda k: gaps[k], default=None)
        return {"longest_gap_s": gaps, "worst": worst,
                "worst_gap_s": gaps.get(worst) if worst else None}

    def write_record(self, rec: dict) -> str | None:
        """launch.json, atomically; on a write error no file (nor an empty .tmp) is left
        and the error is returned, for the console to name."""
        tmp = self.run_dir / (RECORD + ".tmp")
        try:
            tmp.write_text(json.dumps(rec, indent=2, default=str))
            tmp.replace(self.run_dir / RECORD)
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            return f"{RECORD} not written ({exc.strerror or exc})"
        return None


def recover_recording(run_dir: Path) -> str:
    """Repair every segment of a run's recording that fails verification and rebuild
    summary.json and summary.png from the recording alone (issue 7 item 5)."""
    from ..services.recorder.rebuild import rebuild

    try:
        s = rebuild(run_dir, write=True, png=True, repair=True)
    except Exception as exc:
        return f"could not rebuild summary.json from the recording: {str(exc).splitlines()[0]}"
    rec = s.get("recording", {})
    fixed = rec.get("repaired") or []
    return ("rebuilt summary.json from the recording"
            + (f" (repaired {', '.join(map(str, fixed))})" if fixed else ""))
