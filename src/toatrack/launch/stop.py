"""Stopping: SIGTERM, then SIGKILL after the grace, in the node table's stop order (the
producers together, then the recorder, which drains and writes, the router last)."""

from __future__ import annotations

import signal
import subprocess
import time

from ..services import topology
from .base import RECORDER_GRACE_S, Child, signal_group
from .watch import Watcher


class Stopper(Watcher):
    def _terminate(self, children: list[Child], grace: float | None = None) -> None:
        grace = self.grace if grace is None else grace
        for c in children:
            c.expected_exit = True
        live = [(c, c.proc) for c in children if c.proc is not None and c.proc.poll() is None]
        for _, proc in live:
            signal_group(proc.pid, signal.SIGTERM)
            signal_group(proc.pid, signal.SIGCONT)  # a stopped (frozen) one must see it
        end = time.time() + grace
        for c, proc in live:
            try:
                proc.wait(timeout=max(0.0, end - time.time()))
            except subprocess.TimeoutExpired:
                self.say("launch", f"{c.name} ignored SIGTERM for {grace:g} s: SIGKILL")
                signal_group(proc.pid, signal.SIGKILL)
                proc.wait()
        for c in children:
            # kill leftovers in the group (a child's own children), then reap
            if c.proc is not None:
                signal_group(c.proc.pid, signal.SIGKILL)
            if c.pump is not None:
                c.pump.join(timeout=1.0)

    def shutdown(self) -> None:
        """Stop every process in the node table's stop groups (topology.stop_groups)."""
        if self.phase == "stopped":
            return
        self.phase = "stopping"
        for group in topology.stop_groups(self.table):
            names = list(dict.fromkeys(self.process_of[n.name] for n in group
                                       if n.name in self.process_of))
            members = [self.children[n] for n in names if n in self.children]
            if any(n.relays for n in group):
                self._close_session()  # our own session goes before the router
            # the recorder's own exit deadline (RECORDER_EXIT_DEADLINE_S) comes first
            sink = any("**" in n.subscribes for n in group)
            self._terminate(members, grace=max(self.grace, RECORDER_GRACE_S) if sink else None)
        self._close_session()
        if self.zygote is not None:
            self.zygote.stop()
        if self._poller is not None:
            self._poller.join(timeout=2.0)
        self.phase = "stopped"
        with self._log_lock:
            try:
                self._log_file.close()
            except OSError as exc:  # its last lines could not be flushed (a full disk)
                self.log_error = self.log_error or f"launch.log incomplete ({exc.strerror})"
