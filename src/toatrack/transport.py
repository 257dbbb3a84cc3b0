"""Zenoh plumbing shared by every service: flags, session config, health, signals, clock.

Facts this code relies on (design.md §4, zenoh-python 1.10.2):
  * peers relay nothing for each other, so every service is a peer that listens on its own
    (loopback, ephemeral) endpoint, connects to the router and gossips: peers then mesh;
  * a put before the link is up is lost, so a service declares itself ready (liveliness
    token) only after the services it talks to answer its health query (`wait_for`);
  * a session with callback subscribers must be closed or the process hangs at exit;
  * a bare Event.wait() can miss SIGTERM: every loop here waits with a timeout.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import zenoh

from . import messages

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger("toatrack.transport")


# --------------------------------------------------------------------------- flags


def add_zenoh_args(p: argparse.ArgumentParser, *, router: bool = False) -> None:
    """The zenoh-python examples' flags, plus the run's identity."""
    p.add_argument("-e", "--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to (default {DEFAULT_ROUTER}" +
                   (", none for the router)" if router else ")"))
    p.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (default "
                   f"{DEFAULT_ROUTER if router else DEFAULT_LISTEN})")
    p.add_argument("-c", "--config", type=Path, default=None,
                   help="a Zenoh JSON5 config file (flags override its endpoints)")
    p.add_argument("--lease-ms", type=int, default=3000,
                   help="link lease: how fast a hung peer's liveliness token vanishes")
    p.add_argument("--log-level", default=os.environ.get("TOATRACK_LOG", "INFO"))


def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="example1", help="bundled name or TOML path")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE", help="scenario override (repeatable)")
    p.add_argument("--run-id", default="default", help="letters, digits and '-'")
    p.add_argument("--speed", type=float, default=1.0,
                   help="real-time factor: 5 = five times faster than real time")
    p.add_argument("--wait-for", default=None,
                   help="comma list of service/id to wait for before going ready "
                        "(default: the services this one talks to; '' = none)")
    p.add_argument("--wait-timeout", type=float, default=30.0)


def zenoh_config(mode: str = "peer", connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, config_file: Path | None = None,
                 lease_ms: int = 3000) -> zenoh.Config:
    """Peer (or router) config: own loopback listener, router connection, no multicast,
    gossip on, fast connect retries, short lease."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect is None:
        connect = [] if mode == "router" else [DEFAULT_ROUTER]
    if listen is None:
        listen = [DEFAULT_ROUTER if mode == "router" else DEFAULT_LISTEN]
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format=LOG_FORMAT, stream=sys.stderr, force=True)
    zenoh.init_log_from_env_or("error")


# --------------------------------------------------------------------------- process


try:  # loaded once here: dlopen in a forked child (preexec_fn) could deadlock
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:  # not Linux/glibc
    _LIBC = None


EXIT_DEADLINE_S = 8.0  # a stopped service that is not gone by then exits hard

def set_pdeathsig(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send `sig` to this process when its parent dies (prctl PR_SET_PDEATHSIG).

    Used as the runner's preexec_fn so a killed runner leaves no orphans."""
    if _LIBC is not None:
        _LIBC.prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG = 1


class ParentWatch(threading.Thread):
    """Sets `stop` when the parent process changes (belt and braces for PDEATHSIG, which
    fires when the parent *thread* exits)."""

    def __init__(self, stop: threading.Event, on_gone: Callable[[], None] | None = None):
        super().__init__(daemon=True, name="parent-watch")
        self.stop = stop
        self.on_gone = on_gone
        self.parent = os.getppid()

    def run(self) -> None:
        if self.parent == 1:
            return
        while not self.stop.wait(0.5):
            if os.getppid() != self.parent:
                log.warning("parent process %d gone: stopping", self.parent)
                self.stop.set()
                if self.on_gone is not None:
                    self.on_gone()
                return


# --------------------------------------------------------------------------- clock


class EpochClock:
    """Maps epochs to wall time: epoch j at t0 + j * dT / speed (speed = real-time factor)."""

    def __init__(self, epoch_interval: float, speed: float = 1.0, t0: float | None = None):
        if speed <= 0:
            raise ValueError("speed must be > 0")
        self.dt = float(epoch_interval)
        self.speed = float(speed)
        self.t0 = time.time() if t0 is None else float(t0)

    @property
    def wall_interval(self) -> float:
        return self.dt / self.speed

    def sim_time(self, epoch: int) -> float:
        return epoch * self.dt

    def wall_time(self, epoch: int) -> float:
        return self.t0 + epoch * self.wall_interval

    def sleep_until(self, epoch: int, stop: threading.Event) -> bool:
        """Sleep until epoch's wall time; False if `stop` was set meanwhile."""
        while not stop.is_set():
            left = self.wall_time(epoch) - time.time()
            if left <= 0:
                return True
            stop.wait(min(left, 0.05))
        return False


# --------------------------------------------------------------------------- service


class Service:
    """One service process: its session, identity, counters, health and stop signal.

        with Service("anchor", "3", args) as svc:
            svc.session.declare_subscriber(...)
            svc.wait_for(["fusion/0"]); svc.ready()
            while svc.running(): ...
    """

    def __init__(self, name: str, ident: str | int, args: argparse.Namespace,
                 mode: str = "peer", run: str | None = None):
        self.name = name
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
        self._token = None
        self._queryable = None
        self.session = zenoh.open(zenoh_config(
            mode, getattr(args, "connect", None), getattr(args, "listen", None),
            getattr(args, "config", None), getattr(args, "lease_ms", 3000)))
        self._exit_timer: threading.Timer | None = None
        self._install_signals()
        ParentWatch(self.stop, self._arm_exit_deadline).start()

    # -- lifecycle
    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum, _frame):
            self.log.info("signal %d: stopping", signum)
            self.stop.set()
            self._arm_exit_deadline()
            for fn in list(self.on_stop):
                try:
                    fn()
                except Exception:  # a handler must never raise
                    self.log.exception("stop hook failed")

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def _arm_exit_deadline(self) -> None:
        """A stop must end the process: if the clean path (closing the session, the
        recording) has not finished EXIT_DEADLINE_S after the request, exit hard. This
        bounds the life of a child whose runner was killed, whatever it was stuck on."""
        if self._exit_timer is not None:
            return

        def force() -> None:
            self.log.error("still running %.0f s after the stop request: exiting hard",
                           EXIT_DEADLINE_S)
            os._exit(1)

        self._exit_timer = threading.Timer(EXIT_DEADLINE_S, force)
        self._exit_timer.daemon = True
        self._exit_timer.start()

    def running(self, wait: float = 0.0) -> bool:
        if wait > 0:
            self.stop.wait(wait)
        return not self.stop.is_set()

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.stop.set()
        for obj in (self._token, self._queryable):
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:
                pass
        self._token = self._queryable = None
        try:
            self.session.close()
        except Exception:
            pass

    # -- health
    @property
    def health_key(self) -> str:
        return self.keys.health(self.name, self.ident)

    def health(self) -> dict:
        d = {"service": self.name, "id": self.ident, "run": self.run, "pid": os.getpid(),
             "uptime_s": time.time() - self.started, "messages": self.counters.snapshot()}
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
                q.reply(self.health_key, messages.pack(self.health()))
            except Exception:
                self.log.exception("health reply failed")

        self._queryable = self.session.declare_queryable(self.health_key, on_query)
        self._token = self.session.liveliness().declare_token(self.health_key)
        self.log.info("ready: %s (pid %d)", self.health_key, os.getpid())

    def query_health(self, service: str | None = None, timeout: float = 1.0) -> dict[str, dict]:
        """{"service/id": status} of every service answering under this run's prefix."""
        out = {}
        try:
            replies = self.session.get(self.keys.health_all(service), timeout=timeout)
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


def receive(svc: Service, kind: str, dim: int | None,
            handler: Callable[[messages.Message, zenoh.Sample], None]) -> Callable:
    """A subscriber callback that decodes and validates, counts what it drops, and keeps
    any exception in `handler` from killing the Zenoh thread."""

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = messages.decode_sample(key, sample.payload.to_bytes(), svc.run, dim)
        except messages.InvalidMessage as err:
            svc.counters.drop(messages.kind_of_key(key) if kind == "*" else kind, err, key)
            return
        except Exception as err:  # never let a payload crash the service
            svc.counters.drop(kind, messages.InvalidMessage("undecodable", repr(err)), key)
            return
        svc.counters.ok(msg.kind)
        try:
            handler(msg, sample)
        except Exception:
            svc.log.exception("handling %s failed", key)

    return callback
