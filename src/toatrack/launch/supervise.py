"""Supervising a running run: a child that dies is restarted per its node-table restart
policy and reported; a service that stops answering is reported and, past its hang limit,
restarted (liveness.py); one whose token goes (its process alive) is reported lost; a
stalled recorder is reported; and the run's end is recognised (cli.py's rule)."""

from __future__ import annotations

import time
from typing import Any

from ..services import topology
from ..services.recorder.storage import EXIT_STORAGE
from .base import (
    BEHIND_S,
    LOST_GRACE_S,
    MAX_RESTARTS,
    STALL_EPOCHS,
    STALL_QUERIES,
    Child,
    Progress,
    exit_reason,
)
from .liveness import Liveness


class Supervisor(Liveness):
    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._reported_lost: set[str] = set()
        self._stall_reported = False
        self._behind: tuple[float, object] | None = None  # (since, recorder's last estimate)

    def supervise(self) -> None:
        """Notice children that died, restart them per their restart policy, report
        services lost mid-run (token gone, process alive) and a stalled recorder."""
        if not self.supervising or self.phase != "running":
            return
        now = time.time()
        for c in self.children.values():
            self._check_child(c, now)
        self._check_liveness(now)
        self._check_lost(now)
        self._check_recorder(now)

    def _check_child(self, c: Child, now: float) -> None:
        if c.proc is None or c.expected_exit:
            return
        rc = c.proc.poll()
        if rc is None:
            if c.down_since is not None and c.healths <= self._alive:
                self._back(c, now)
            return
        if c.handled == c.proc.pid:
            return
        c.handled = c.proc.pid
        if c.spec.clock and rc == 0:
            return  # the target ends the run by exiting 0
        self._on_death(c, rc)

    def _back(self, c: Child, now: float) -> None:
        assert c.down_since is not None
        self.say("launch", f"{c.name} is back ({now - c.down_since:.1f} s down)")
        for inc in reversed(self.incidents):
            if inc.get("process") == c.name and "back_after_s" not in inc:
                inc["back_after_s"] = round(now - c.down_since, 3)
                inc["back_at_epoch"] = self.current_epoch()
                break
        c.down_since = None

    def _check_lost(self, now: float) -> None:
        for who, since in list(self._gone.items()):
            if now - since < LOST_GRACE_S or who in self._reported_lost:
                continue
            owner = self.owner_of.get(who)
            if owner is None or who in self._alive:
                self._gone.pop(who, None)
                continue
            c = self.children[owner]
            if not self.alive(owner) or c.down_since is not None or self._planned(who):
                self._gone.pop(who, None)  # its death is reported as such
                continue
            self._reported_lost.add(who)
            self.warn(f"{who} lost mid-run (its liveliness token is gone, its process "
                      f"{owner} still runs)", kind="lost", process=owner, service=who)

    def _planned(self, who: str) -> bool:
        """A planned stop is not a loss: the run ending, the target after its last epoch, or
        a service that announced it is stopping (its `<health key>/stopping` token, or
        state "stopping" in its health reply: asked once here, when its token is gone)."""
        if self.phase in ("stopping", "stopped") or who in self._stopping:
            return True
        if who.startswith("target/") and self.target_status.get("state") == "done":
            return True
        service, _, ident = who.partition("/")
        reply = self._query(service, ident) if self.session is not None else None
        return reply is not None and reply.get("state") in ("stopping", "stopped", "done")

    def _on_death(self, c: Child, rc: int) -> None:
        policy = c.spec.restart
        why = exit_reason(rc)
        if c.spec.service == "recorder" and rc == EXIT_STORAGE:
            # a full disk (or another write error) ended the recording; a restart would
            # meet the same disk: the run ends, the recorder's line says why
            line = c.last_line().split(": ", 1)[-1]
            self.incidents.append({"t": self.elapsed(), "epoch": self.current_epoch(),
                                   "kind": "storage-error", "process": c.name, "exit": why,
                                   "last_line": line, "restarted": False})
            c.down_since = time.time()
            self._stopping_fatal = f"the recorder stopped: {line}"
            return
        restart = policy == topology.ALWAYS or (policy == topology.ON_FAILURE and rc != 0)
        detail = {"kind": "died", "process": c.name, "exit": why, "policy": policy,
                  "last_line": c.last_line()}
        c.down_since = time.time()
        if rc == 0 and not restart:  # it stopped cleanly (asked to): a planned stop
            self.say("launch", f"{c.name} stopped (exit status 0) at epoch "
                               f"{self.current_epoch()}: not restarted (restart policy {policy})")
            self.incidents.append({"t": self.elapsed(), "epoch": self.current_epoch(),
                                   **detail, "kind": "stopped", "restarted": False})
            return
        if restart and c.restarts < MAX_RESTARTS:
            self.warn(f"{c.name} died ({why}) at epoch {self.current_epoch()}: restarting "
                      f"(restart policy {policy})", **detail, restarted=True)
            self.restart(c.name)
            return
        note = (f"not restarted (restart policy {policy})" if not restart else
                f"not restarted again ({c.restarts} restarts)")
        self.warn(f"{c.name} died ({why}) at epoch {self.current_epoch()}: {note}", **detail,
                  restarted=False)
        if c.spec.clock or c.spec.relays or c.spec.service in ("fusion", "recorder"):
            self._stopping_fatal = f"{c.name} died ({why}) and was {note}"

    def _check_recorder(self, now: float) -> None:
        if self._stall_reported or "recorder" not in self.children:
            return
        c = self.children["recorder"]
        if not self.alive("recorder") or c.down_since is not None:
            return
        interval = self.sc.epoch_interval / self.speed
        newest = max(self.estimates, default=-1)
        last = self.recorder_status.get("last_estimate", -1)
        since = max(self._recorder_seen, c.started_at, self.t_ready or 0.0)
        silent = (now - since > max(3.0, 4 * interval)
                  and self._recorder_misses >= STALL_QUERIES)
        behind = (isinstance(last, int) and newest - last >= STALL_EPOCHS
                  and (newest - last) * interval >= 2.0 and now - since < 1.5
                  and now - max(c.started_at, self.t_ready or 0.0) > 5.0)
        # behind for a while with no progress (a burst of estimates, a restarted fusion's
        # catch-up say, reaches the runner before the recorder's next health reply)
        if not behind or self._behind is None or self._behind[1] != last:
            self._behind = (now, last) if behind else None
        behind = self._behind is not None and now - self._behind[0] >= BEHIND_S
        if silent or behind:
            self._stall_reported = True
            what = ("does not answer its health query" if silent else
                    f"has recorded up to epoch {last}, the run is at {newest}")
            self.warn(f"the recorder is stalled: it {what}", kind="stalled",
                      process="recorder")

    def wait_done(self, progress: Progress | None = None,
                  timeout: float | None = None) -> bool:
        """Until the target has emitted every epoch and the last estimate is in (or that
        cannot happen any more), supervising the children meanwhile. True when the run
        completed (see the module doc); otherwise `failure` says why."""
        wall = self.epochs * self.sc.epoch_interval / self.speed
        deadline = time.time() + (timeout if timeout is not None else wall * 2 + 30)
        target_done_at = None
        next_progress = 0.0
        while not self.stop.is_set() and time.time() < deadline:
            self.stop.wait(0.1)
            self.supervise()
            if progress is not None and time.time() >= next_progress:
                self._report(progress)
                next_progress = time.time() + 0.25
            if self._stopping_fatal:
                break
            if target_done_at is None and (not self.alive("target")
                                           or self.target_status.get("state") == "done"):
                target_done_at = time.time()
            if target_done_at is not None and self._last_estimate_trusted():
                break
            if target_done_at is not None and time.time() > target_done_at + 2.0 + wall / 10:
                break  # the last epochs will not come
        if self.session is not None:
            self.query_fusion()  # its last counters, for the verdict
        self.failure = self.incomplete()
        self._report(progress)
        return not self.failure
