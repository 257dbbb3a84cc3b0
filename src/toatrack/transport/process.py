"""The process around a service: logging, dying with the runner (parent-death signal,
parent watch), noticing its own stalls, and the deadlines after which a stopped service
exits hard. Nothing here talks to Zenoh but the log set-up."""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

import zenoh

STACKS_SIGNAL = signal.SIGUSR1  # a service prints its threads' stacks on it (the runner
# sends it to a service that stops answering while its process runs)
PARENT_PID_ENV = "TOATRACK_PARENT_PID"  # set by the runner: the pid a child must have as parent
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger("toatrack.transport")


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format=LOG_FORMAT, stream=sys.stderr, force=True)
    zenoh.init_log_from_env_or("error")





_LIBC: ctypes.CDLL | None
try:
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:  # not Linux/glibc
    _LIBC = None


# A stopped service that is not gone by then exits hard: below the runner's default grace
# (5 s, --grace) and compose's (10 s), so a service stops within its grace whatever its
# clean path is stuck on (a mobile took 10 s across hosts). The recorder gets longer:
# closing its recording may wait up to 10 s for the file sink (RunRecording.close); the
# runner gives it RECORDER_EXIT_DEADLINE_S + 1 s before SIGKILL (launch.Runner.shutdown).
EXIT_DEADLINE_S = 4.0
ALARM_AFTER_S = 0.5  # SIGALRM (no handler: the process ends) this long after the deadline
RECORDER_EXIT_DEADLINE_S = 14.0


def set_pdeathsig(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send `sig` to this process when its parent dies (prctl PR_SET_PDEATHSIG).

    Called by each service itself (Service.__init__), not as a preexec_fn: the runner has
    threads, and running Python between fork and exec in a threaded parent can deadlock."""
    if _LIBC is not None:
        _LIBC.prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG = 1


def adopt_parent(sig: int = signal.SIGTERM) -> int | None:
    """Die with the runner: set PR_SET_PDEATHSIG, then close the race where the runner died
    before that call. The runner puts its pid in TOATRACK_PARENT_PID; if our parent is
    not that pid any more, exit at once (status 1). Returns the expected parent pid.
    Idempotent (the last call's signal holds).

    Only for the runner's children: a service started by hand, under nohup or by compose
    (TOATRACK_PARENT_PID unset) is left alone and None is returned."""
    want = os.environ.get(PARENT_PID_ENV)
    if not want:
        return None
    try:
        parent = int(want)
    except ValueError:
        return None
    set_pdeathsig(sig)
    if os.getppid() != parent:
        sys.stderr.write(f"toatrack: parent process {parent} is gone: exiting\n")
        sys.stderr.flush()
        raise SystemExit(1)
    return parent


class ParentWatch(threading.Thread):
    """Sets `stop` when the parent process changes (belt and braces for PDEATHSIG, which
    fires when the parent *thread* exits)."""

    def __init__(self, stop: threading.Event, on_gone: Callable[[], None] | None = None,
                 parent: int | None = None):
        super().__init__(daemon=True, name="parent-watch")
        self.stop = stop
        self.on_gone = on_gone
        self.parent = os.getppid() if parent is None else parent

    def run(self) -> None:
        if self.parent == 1:
            return
        while True:
            if os.getppid() != self.parent:
                log.warning("parent process %d gone: stopping", self.parent)
                self.stop.set()
                if self.on_gone is not None:
                    self.on_gone()
                return
            if self.stop.wait(0.5):
                return


STALL_TICK_S = 0.2
STALL_S = 1.0  # a tick this much later than due: the process did not run meanwhile


class StallWatch(threading.Thread):
    """Notices that this process did not run for a while (stopped by SIGSTOP, starved,
    swapped): a tick that comes STALL_S late. A service reads it to tell its own stall
    from its peers' faults: after one, what arrives in a burst is stale and the tokens
    that went meanwhile may be its own links' doing (`Service.stalled_within`)."""

    def __init__(self, stop: threading.Event, logger: logging.Logger) -> None:
        super().__init__(daemon=True, name="stall-watch")
        self.stop = stop
        self.log = logger
        self.last = time.monotonic()
        self.stalls: list[dict] = []  # the last ones: {"ended": wall time, "seconds": gap}
        self.count = 0
        self.hooks: list[Callable[[float], None]] = []

    def run(self) -> None:
        while not self.stop.wait(STALL_TICK_S):
            now = time.monotonic()
            gap, self.last = now - self.last, now
            if gap < STALL_S + STALL_TICK_S:
                continue
            self.count += 1
            self.stalls = [*self.stalls[-4:], {"ended": time.time(), "seconds": round(gap, 3)}]
            self.log.warning("this process did not run for %.1f s (stopped or starved)", gap)
            for fn in list(self.hooks):
                try:
                    fn(gap)
                except Exception:
                    self.log.exception("stall hook failed")

    def within(self, seconds: float) -> bool:
        """A stall is going on (this thread has not run since), or one ended `seconds` ago
        or less."""
        if time.monotonic() - self.last >= STALL_S + STALL_TICK_S:
            return True
        return bool(self.stalls) and time.time() - self.stalls[-1]["ended"] <= seconds


# --------------------------------------------------------------------------- clock
