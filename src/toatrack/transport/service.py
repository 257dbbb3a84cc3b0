"""One service process on the wire: its session, health queryable and liveliness token,
stop signals and exit deadline, and the wait for its peers before it declares itself
ready (the facts this relies on: the package docstring)."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable
from types import FrameType, TracebackType

import zenoh

from .. import messages
from .config import SECURE_CLIENT, secure_identity, zenoh_config
from .process import (
    ALARM_AFTER_S,
    EXIT_DEADLINE_S,
    STACKS_SIGNAL,
    ParentWatch,
    StallWatch,
    adopt_parent,
)

# what the run's data travels with: a sender waits rather than drops when a link is busy,
# so what fusion, the navigator and the recorder count is what was sent (Zenoh's default
# for put is DROP; loopback links are never congested for long)
RELIABLE_CC = zenoh.CongestionControl.BLOCK
STOPPING = messages.STOPPING  # last chunk of the token of a service leaving on purpose
STOP_SETTLE_S = 0.05  # between that token and the health token's undeclaration
NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE  # for health queries (see query_health)


class Service:
    """One service process: its session, identity, counters, health and stop signal.

        with Service("anchor", "3", args) as svc:
            svc.session.declare_subscriber(...)
            svc.wait_for(["fusion/0"]); svc.ready()
            while svc.running(): ...
    """

    def __init__(self, name: str, ident: str | int, args: argparse.Namespace,
                 mode: str = "peer", run: str | None = None,
                 exit_deadline_s: float = EXIT_DEADLINE_S,
                 parent_death_signal: int = signal.SIGKILL) -> None:
        # SIGKILL by default: when the runner is gone nobody needs a clean exit, and the
        # kernel's kill cannot be stalled (a Python handler, or our exit timers, can be, by
        # a thread stuck in native code holding the GIL). The recorder asks for SIGTERM: it
        # must close its recording.
        parent = adopt_parent(parent_death_signal)
        self.name = name
        self.exit_deadline_s = float(exit_deadline_s)
        self.ident = str(ident)
        self.args = args
        self.run = run if run is not None else getattr(args, "run_id", "default")
        self.keys = messages.Keys(self.run)
        self.log = logging.getLogger(f"toatrack.{name}")
        self.counters = messages.DropCounter(service=f"{name}/{ident}", logger=self.log)
        self.stop = threading.Event()
        self.started = time.time()
        self.status: dict = {"state": "starting"}
        self.status_fn: Callable[[], dict] | None = None
        self.on_stop: list[Callable[[], None]] = []
        self._token: zenoh.LivelinessToken | None = None
        self._queryable: zenoh.Queryable | None = None
        # the "<health key>/stopping" token (False: gone / failed)
        self._stopping: zenoh.LivelinessToken | bool | None = None
        if mode == "peer" and getattr(args, "mode", None):
            mode = args.mode
        self.session = zenoh.open(zenoh_config(
            mode, getattr(args, "connect", None), getattr(args, "listen", None),
            getattr(args, "config", None), getattr(args, "lease_ms", None),
            secure_identity(getattr(args, "secure", None), name, self.ident),
            getattr(args, "secure_mode", SECURE_CLIENT), getattr(args, "cfg", None)))
        self._exit_timer: threading.Timer | None = None
        # SIGUSR1 prints every thread's stack to stderr (from the C handler: no GIL
        # needed), so a service that stops answering can say where it is stuck
        faulthandler.register(STACKS_SIGNAL, all_threads=True, chain=False)
        self.stall_watch = StallWatch(self.stop, self.log)
        self.stall_watch.start()
        self._install_signals()
        if parent is not None:  # started by the runner
            ParentWatch(self.stop, self._arm_exit_deadline, parent).start()

    # -- lifecycle
    # every Service of this process: a signal stops them all (an anchor group hosts several)
    _in_process: list[Service] = []

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        first = not Service._in_process
        Service._in_process.append(self)
        if not first:
            return

        def handler(signum: int, _frame: FrameType | None) -> None:
            for svc in list(Service._in_process):
                svc._on_signal(signum)

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def _on_signal(self, signum: int) -> None:
        # the deadline first: announcing talks to Zenoh, which may block on a dead link
        self._arm_exit_deadline()
        self.log.info("signal %d: stopping", signum)
        self.stop.set()
        self.announce_stopping()
        for fn in list(self.on_stop):
            try:
                fn()
            except Exception:  # a handler must never raise
                self.log.exception("stop hook failed")

    def _arm_exit_deadline(self) -> None:
        """A stop must end the process: if the clean path (closing the session, the
        recording) has not finished `exit_deadline_s` after the request, exit hard. This
        bounds the life of a child whose runner was killed, whatever it was stuck on."""
        if self._exit_timer is not None:
            return

        def force() -> None:
            self.log.error("still running %.0f s after the stop request: exiting hard",
                           self.exit_deadline_s)
            os._exit(1)

        # and a backstop that needs no GIL (a thread blocked in native code holding it, or
        # the interpreter's finalization, where daemon threads no longer run, would stall
        # the timer): SIGALRM's default action ends the process half a second later
        try:
            signal.setitimer(signal.ITIMER_REAL, self.exit_deadline_s + ALARM_AFTER_S)
        except (AttributeError, ValueError, OSError):
            pass
        self._exit_timer = threading.Timer(self.exit_deadline_s, force)
        self._exit_timer.daemon = True
        self._exit_timer.start()

    @property
    def on_stall(self) -> list[Callable[[float], None]]:
        """Hooks called with the stall's length when this process resumes from one."""
        return self.stall_watch.hooks

    def stalled_within(self, seconds: float) -> bool:
        """Whether this process is just back from a stall (StallWatch.within)."""
        return self.stall_watch.within(seconds)

    def running(self, wait: float = 0.0) -> bool:
        if wait > 0:
            self.stop.wait(wait)
        return not self.stop.is_set()

    def __enter__(self) -> Service:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, _exc: BaseException | None,
                 _tb: TracebackType | None) -> None:
        # leaving the block normally, or by SystemExit / Ctrl-C, is a planned stop; an
        # exception is not (the service is reported lost)
        self.close(planned=exc_type is None or issubclass(exc_type, (SystemExit,
                                                                      KeyboardInterrupt)))

    def announce_stopping(self, settle_s: float = 0.0) -> None:
        """Say "I am leaving on purpose" before leaving: state "stopping" in the health
        reply and a second liveliness token, `<health key>/stopping`, declared before the
        main one goes (the recorder, fusion and the runner then log a planned stop, not a
        loss). Idempotent; a service killed outright says nothing, and is reported lost."""
        if self._stopping is not None or self._token is None:
            return
        if self.status.get("state") not in ("done",):
            self.status["state"] = "stopping"
        try:
            self._stopping = self.session.liveliness().declare_token(
                f"{self.health_key}/{STOPPING}")
        except Exception as exc:
            self._stopping = False
            self.log.debug("stop announcement failed: %s", exc)
            return
        if settle_s > 0:  # let it reach the others before the main token goes
            time.sleep(settle_s)

    def close(self, planned: bool = True) -> None:
        self.stop.set()
        if planned:
            self.announce_stopping(settle_s=STOP_SETTLE_S)
        stopping = self._stopping if not isinstance(self._stopping, bool) else None
        for obj in (self._token, self._queryable, stopping):
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:
                pass
        self._token = self._queryable = None
        self._stopping = False
        try:
            self.session.close()
        except Exception:
            pass
        if self in Service._in_process:
            Service._in_process.remove(self)

    # -- health
    @property
    def health_key(self) -> str:
        return self.keys.health(self.name, self.ident)

    def health(self) -> dict:
        d = {"service": self.name, "id": self.ident, "run": self.run, "pid": os.getpid(),
             "uptime_s": time.time() - self.started, "messages": self.counters.snapshot(),
             "stalls": self.stall_watch.count}
        d.update(self.status)
        if self.status_fn is not None:
            try:
                d.update(self.status_fn())
            except Exception as exc:
                d["status_error"] = repr(exc)
        return d

    def ready(self, status_fn: Callable[[], dict] | None = None) -> None:
        """Declare the health queryable and the liveliness token: "I am up and linked"."""
        self.status_fn = status_fn or self.status_fn
        self.status["state"] = "running"

        def on_query(q: zenoh.Query) -> None:
            try:
                q.reply(self.health_key, messages.pack(self.health()),
                        encoding=messages.ENCODINGS["health"])
            except Exception:
                self.log.exception("health reply failed")

        self._queryable = self.session.declare_queryable(self.health_key, on_query)
        self._token = self.session.liveliness().declare_token(self.health_key)
        self.log.info("ready: %s (pid %d)", self.health_key, os.getpid())

    def query_health(self, service: str | None = None, timeout: float = 1.0) -> dict[str, dict]:
        """{"service/id": status} of every service answering under this run's prefix."""
        out = {}
        try:
            # no consolidation: replies as they come. With the default one replies are held
            # until every route has answered, so one peer whose link is going down makes
            # the whole query come back empty, every time until the link is gone.
            replies = self.session.get(self.keys.health_all(service), timeout=timeout,
                                       consolidation=NO_CONSOLIDATION)
            for rep in replies:
                if rep.ok is None:
                    continue
                pk = messages.parse_key(str(rep.ok.key_expr))
                try:
                    out[f"{pk.service}/{pk.ident}"] = messages.unpack(rep.ok.payload.to_bytes())
                except Exception:
                    out[f"{pk.service}/{pk.ident}"] = {}
        except Exception as exc:
            self.log.debug("health query failed: %s", exc)
        return out

    def run_epoch(self, timeout: float = 0.3) -> int:
        """The target's latest emitted epoch (its health reply), -1 if it is not up: a
        service (re)started mid-run starts its epoch window there, not at 0."""
        for st in self.query_health("target", timeout=timeout).values():
            e = st.get("epoch") if isinstance(st, dict) else None
            if isinstance(e, int) and not isinstance(e, bool) and 0 <= e < messages.MAX_EPOCH:
                return e
        return -1

    def wait_for(self, peers: Iterable[str], timeout: float = 30.0) -> bool:
        """Wait until every "service/id" in `peers` answers a health query (so our links to
        it are up); False on timeout or stop."""
        want = set(p for p in peers if p)
        if not want:
            return True
        deadline = time.time() + timeout
        seen: set[str] = set()
        while self.running() and time.time() < deadline:
            seen = set(self.query_health(timeout=0.5))
            if want <= seen:
                self.stop.wait(0.05)  # let declarations that raced the replies land
                return True
            self.stop.wait(0.05)
        if self.running():
            self.log.warning("still missing after %.0f s: %s", timeout, sorted(want - seen))
        return False


def wait_list(arg: str | None, default: Iterable[str]) -> list[str]:
    """--wait-for value (comma list) or the service's default."""
    if arg is None:
        return list(default)
    return [s.strip() for s in arg.split(",") if s.strip()]
