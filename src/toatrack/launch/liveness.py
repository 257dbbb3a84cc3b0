"""Liveness, not only liveliness: a liveliness token says a session's links are up (Zenoh's
own threads keep it), not that the service does anything. The runner asks every service's
health queryable POLL_S apart (watch.Watcher.poll_once), and a reply needs the service's
interpreter. A service silent for its node's `answer_s` is reported, with its process state
(stopped by a signal, or running but silent); one silent for `hang_s` is killed and
restarted per its restart policy; one that answers again is said to be back."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

from .. import transport
from ..services import topology
from .base import MAX_RESTARTS, Child, signal_group
from .start import Starter

STATES = {"T": "stopped (SIGSTOP?)", "t": "stopped by a tracer", "D": "in uninterruptible "
          "I/O", "R": "running", "S": "sleeping", "Z": "a zombie"}


def process_state(pid: int) -> str:
    """The process's state in words (from /proc/<pid>/stat), "" if unknown."""
    try:
        code = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return ""
    return STATES.get(code, code)


class Liveness(Starter):
    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._silent: dict[str, dict] = {}  # process name -> its open "silent" incident

    def _check_liveness(self, now: float) -> None:
        if self.target_status.get("state") == "done":
            return  # the run is ending: services stop as they finish
        for c in self.children.values():
            if c.proc is None or c.expected_exit or c.down_since is not None:
                continue
            if c.proc.poll() is not None:
                continue  # a death: reported as such
            self._check_answers(c, now)

    def _last_answer(self, c: Child) -> float | None:
        """When the slowest of its services last answered (None: not all have yet, since
        its start: a service is watched from its first answer on)."""
        times = [self.answered.get(who) for who in c.healths]
        if any(t is None or t < c.started_at for t in times):
            return None
        return min(t for t in times if t is not None)

    def _check_answers(self, c: Child, now: float) -> None:
        last = self._last_answer(c)
        inc = self._silent.get(c.name)
        if last is None:
            return
        silent = now - last
        if inc is not None and silent < c.spec.answer_s:
            self._answers_again(c, inc, now)
            return
        if silent < c.spec.answer_s:
            return
        if inc is None:
            assert c.proc is not None
            state = process_state(c.proc.pid)
            if state == STATES["Z"]:
                return  # it just exited: a death, reported as such
            what = f"its process is {state}" if state else "its process runs"
            self._silent[c.name] = inc = {"kind": "silent", "process": c.name,
                                          "since": round(last - (self.t_start or 0.0), 3),
                                          "process_state": state, "restarted": False}
            if not state.startswith("stopped"):  # running but silent: where is it stuck?
                signal_group(c.proc.pid, transport.STACKS_SIGNAL)
                what += "; its threads' stacks are in launch.log"
            self.warn(f"{c.name} has not answered its health query for {silent:.1f} s "
                      f"({what}; deadline {c.spec.answer_s:g} s)", **inc)
            inc = self.incidents[-1]
            self._silent[c.name] = inc
        hang = c.spec.hang_s
        if hang is not None and silent >= hang and not inc.get("killed"):
            self._kill_hung(c, inc, silent)

    def _answers_again(self, c: Child, inc: dict, now: float) -> None:
        gap = now - (self.t_start or 0.0) - inc["since"]
        inc["back_after_s"] = round(gap, 3)
        inc["back_at_epoch"] = self.current_epoch()
        self.say("launch", f"{c.name} answers again ({gap:.1f} s silent)")
        del self._silent[c.name]

    def _kill_hung(self, c: Child, inc: dict, silent: float) -> None:
        """Silent past its hang limit: SIGKILL (a stopped process cannot act on SIGTERM),
        then restarted per its restart policy, as a death would be."""
        assert c.proc is not None
        proc = c.proc
        policy = c.spec.restart
        restart = policy != topology.NEVER and c.restarts < MAX_RESTARTS
        inc["killed"] = True
        inc["restarted"] = restart
        c.handled = proc.pid  # not a death of its own
        signal_group(proc.pid, signal.SIGKILL)
        try:
            proc.wait(timeout=5.0)
        except Exception:
            pass
        note = (f"restarting (restart policy {policy})" if restart else
                f"not restarted (restart policy {policy}, {c.restarts} restarts)")
        self.warn(f"{c.name} silent for {silent:.1f} s (hang limit {c.spec.hang_s:g} s): "
                  f"killed, {note}", kind="hung", process=c.name, restarted=restart)
        del self._silent[c.name]
        c.down_since = time.time()
        if restart:
            self.restart(c.name)
        elif c.spec.clock or c.spec.relays or c.spec.service in ("fusion", "recorder"):
            self._stopping_fatal = f"{c.name} hung and was killed; {note}"
