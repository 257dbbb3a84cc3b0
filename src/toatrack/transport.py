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
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zenoh

from . import messages
from .identity import Identity

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_SECURE_ROUTER = "tls/127.0.0.1:7447"
DEFAULT_SECURE_LISTEN = "tls/127.0.0.1:0"
# Zenoh's own default: a link whose peer sent nothing for this long is closed. 3 s made a
# service frozen for 3 s (SIGSTOP) lose every link: on SIGCONT it saw every peer's token
# go (a fusion marked all 15 anchors lost). Hangs are the runner's to see (it asks every
# service's health, launch/liveness.py); a killed process's links close at once anyway.
DEFAULT_LEASE_MS = 10000
# what the run's data travels with: a sender waits rather than drops when a link is busy,
# so what fusion, the navigator and the recorder count is what was sent (Zenoh's default
# for put is DROP; loopback links are never congested for long)
RELIABLE_CC = zenoh.CongestionControl.BLOCK
STOPPING = messages.STOPPING  # last chunk of the token of a service leaving on purpose
STOP_SETTLE_S = 0.05  # between that token and the health token's undeclaration
SECURE_CLIENT, SECURE_PEER = "client", "peer"
SECURE_MODES = (SECURE_CLIENT, SECURE_PEER)
NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE  # for health queries (see query_health)
STACKS_SIGNAL = signal.SIGUSR1  # a service prints its threads' stacks on it (the runner
# sends it to a service that stops answering while its process runs)
PARENT_PID_ENV = "TOATRACK_PARENT_PID"  # set by the runner: the pid a child must have as parent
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
                   help="a Zenoh JSON5 config file: what it sets is kept, except what a "
                        "flag given here sets")
    if not router:
        p.add_argument("-m", "--mode", choices=("peer", "client"), default=None,
                       help="Zenoh session mode (default peer: peers mesh with each other; "
                            "a client links to the router only, which forwards its traffic: "
                            "what many light nodes on one host want, e.g. anchor groups)")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="mutual TLS with DIR/ca.pem and this node's DIR/<role>-<id>.pem/.key "
                        "(python -m toatrack.security makes them); the router enforces "
                        "DIR/policy.json5; TLS endpoints (default "
                        f"{DEFAULT_SECURE_ROUTER})")
    p.add_argument("--secure-mode", choices=SECURE_MODES, default=SECURE_CLIENT,
                   help="with --secure: 'client' (default): every service a client of the "
                        "router, which enforces the policy; 'peer': peers that mesh, each "
                        "enforcing the policy itself")
    p.add_argument("--cfg", action="append", default=None, type=_cfg_pair, metavar="KEY:VALUE",
                   help="any Zenoh config change, as in the zenoh-python examples: KEY a "
                        "config path, VALUE JSON5, e.g. --cfg 'transport/unicast/max_links:2' "
                        "(repeatable; applied last, so it wins over the other flags)")
    p.add_argument("--lease-ms", type=int, default=None,
                   help=f"link lease: how fast a hung peer's liveliness token vanishes "
                        f"(default {DEFAULT_LEASE_MS})")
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


# the keys zenoh_config sets (when neither a flag nor the config file does)
CONFIG_KEYS = ("mode", "connect/endpoints", "listen/endpoints", "connect/retry",
               "connect/timeout_ms", "scouting/multicast/enabled", "scouting/gossip/enabled",
               "transport/link/tx/lease")
CLIENT_CONNECT_TIMEOUT_MS = 30000  # a client's open waits this long for the router
# and with a secure identity
TLS_KEYS = ("root_ca_certificate", "enable_mtls", "listen_certificate", "listen_private_key",
            "connect_certificate", "connect_private_key", "verify_name_on_connect",
            "close_link_on_expiration")
SECURE_KEYS = (*(f"transport/link/tls/{k}" for k in TLS_KEYS), "transport/link/protocols",
               "access_control")


def secure_identity(directory: Path | str | None, service: str, ident: str | int):
    """The Identity (identity.py, security.Identity) of `service/ident` in a --secure
    directory (None: insecure)."""
    if directory is None:
        return None
    return Identity(Path(directory), f"{service}-{ident}")


def config_values(mode: str = "peer", connect: Iterable[str] | None = None,
                  listen: Iterable[str] | None = None, config_file: Path | None = None,
                  lease_ms: int | None = None, secure: Any = None,
                  secure_mode: str = SECURE_CLIENT) -> dict:
    """What zenoh_config inserts, {key: value}: a flag given (not None) always wins; a key
    the config file sets is kept (absent here); every other key gets our default (peer or
    the service's mode, own loopback listener, router connection, no multicast, gossip
    on, fast connect retries, short lease).

    With `secure` (a security.Identity): mutual TLS with its certificate on every link,
    TLS the only protocol, TLS endpoints; in `secure_mode` "client" a peer becomes a
    client of the router (peers would link to each other directly, past the router's
    policy) and only the router loads the access-control policy; in "peer" every node
    loads it, so each link is checked at whichever end receives.

    "The file sets a key" is read as "its value differs from zenoh's default", since
    zenoh-python parses the JSON5 and keeps no trace of what was written: a file that
    spells out a zenoh default (e.g. `connect: {endpoints: []}`) gets ours instead."""
    if secure_mode not in SECURE_MODES:
        raise ValueError(f"secure mode must be one of {SECURE_MODES}: {secure_mode!r}")
    from_file, file_mode = _set_by_file(config_file, secure is not None)
    if secure is not None and mode == "peer" and secure_mode == SECURE_CLIENT:
        mode = "client"
    eff_mode = file_mode or mode
    out: dict = {} if "mode" in from_file else {"mode": mode}
    out.update(_endpoints(eff_mode, connect, listen, from_file, secure is not None))
    defaults: dict[str, Any] = {
        "connect/retry": {"period_init_ms": 50, "period_max_ms": 1000,
                          "period_increase_factor": 2},
        "scouting/multicast/enabled": False, "scouting/gossip/enabled": True,
        "transport/link/tx/lease": DEFAULT_LEASE_MS}
    if eff_mode == "client":  # zenoh's client default (0) fails at once without a router
        defaults["connect/timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS
    out.update({k: v for k, v in defaults.items() if k not in from_file})
    if lease_ms is not None:
        out["transport/link/tx/lease"] = int(lease_ms)
    if secure is not None:
        out.update(_secure_values(secure, eff_mode, secure_mode, from_file))
    return out


def _set_by_file(config_file: Path | None, secure: bool) -> tuple[set[str], str | None]:
    """The keys of ours a config file sets (differs from zenoh's default), and its mode."""
    if config_file is None:
        return set(), None
    conf, base = zenoh.Config.from_file(str(config_file)), zenoh.Config()
    keys = CONFIG_KEYS + (SECURE_KEYS if secure else ())
    from_file = {k for k in keys if conf.get_json(k) != base.get_json(k)}
    mode = json.loads(conf.get_json("mode")) if "mode" in from_file else None
    return from_file, mode


def _endpoints(mode: str, connect: Iterable[str] | None, listen: Iterable[str] | None,
               from_file: set[str], secure: bool) -> dict:
    router_ep = DEFAULT_SECURE_ROUTER if secure else DEFAULT_ROUTER
    listen_ep = DEFAULT_SECURE_LISTEN if secure else DEFAULT_LISTEN
    out: dict = {}
    if connect is not None:
        out["connect/endpoints"] = list(connect)
    elif "connect/endpoints" not in from_file:
        out["connect/endpoints"] = [] if mode == "router" else [router_ep]
    if listen is not None:
        out["listen/endpoints"] = list(listen)
    elif "listen/endpoints" not in from_file and mode != "client":
        out["listen/endpoints"] = [router_ep if mode == "router" else listen_ep]
    return out


def _secure_values(secure: Any, mode: str, secure_mode: str, from_file: set[str]) -> dict:
    enforce = mode == "router" or (mode == "peer" and secure_mode == SECURE_PEER)
    secure.check(need_policy=enforce and "access_control" not in from_file)
    out = {f"transport/link/tls/{k}": v for k, v in secure.tls().items()
           if f"transport/link/tls/{k}" not in from_file}
    if "transport/link/protocols" not in from_file:
        out["transport/link/protocols"] = ["tls"]
    if enforce and "access_control" not in from_file:
        out["access_control"] = secure.load_policy()
    return out


def _cfg_pair(text: str) -> tuple[str, str]:
    """`--cfg KEY:VALUE` split at the first colon (VALUE is JSON5, checked by Zenoh)."""
    key, sep, value = text.partition(":")
    if not sep or not value:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE, got {text!r}")
    return key, value


def zenoh_config(mode: str = "peer", connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, config_file: Path | None = None,
                 lease_ms: int | None = None, secure=None,
                 secure_mode: str = SECURE_CLIENT,
                 cfg: Iterable[tuple[str, str]] | None = None) -> zenoh.Config:
    """The session config: the file (if any) with `config_values` inserted, then the
    `--cfg` pairs (a bad one raises ValueError naming it)."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    for key, value in config_values(mode, connect, listen, config_file, lease_ms, secure,
                                    secure_mode).items():
        conf.insert_json5(key, json.dumps(value))
    for key, value in cfg or ():
        try:
            conf.insert_json5(key, value)
        except Exception as err:  # zenoh raises its own error type
            raise ValueError(f"--cfg {key}:{value}: {err}") from err
    return conf


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format=LOG_FORMAT, stream=sys.stderr, force=True)
    zenoh.init_log_from_env_or("error")


# --------------------------------------------------------------------------- process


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
            stop.wait(min(left, 0.5))  # a stop wakes it; the cap only bounds a missed one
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
                 mode: str = "peer", run: str | None = None,
                 exit_deadline_s: float = EXIT_DEADLINE_S,
                 parent_death_signal: int = signal.SIGKILL):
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

        def handler(signum, _frame):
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

    def __exit__(self, exc_type, _exc, _tb) -> None:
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


# encodings a receiver takes: none declared (a bare put's zenoh/bytes) or msgpack's
MSGPACK_MIMES = frozenset({messages.MSGPACK_MIME, "application/msgpack", "application/x-msgpack"})


def payload_problem(sample: zenoh.Sample) -> messages.InvalidMessage | None:
    """Why a sample must be dropped before decoding: a payload over
    messages.MAX_PAYLOAD_BYTES ("too-large", measured with len(ZBytes), which copies
    nothing), or a declared encoding that is not msgpack ("wrong-encoding")."""
    size = len(sample.payload)
    if size > messages.MAX_PAYLOAD_BYTES:
        return messages.InvalidMessage("too-large",
                                       f"{size} bytes > {messages.MAX_PAYLOAD_BYTES}")
    enc = sample.encoding
    if enc != zenoh.Encoding.ZENOH_BYTES and str(enc).split(";", 1)[0] not in MSGPACK_MIMES:
        return messages.InvalidMessage("wrong-encoding", str(enc)[:60])
    return None


def receive(svc: Service, kind: str, dim: int | None,
            handler: Callable[[Any, zenoh.Sample], None]) -> Callable:
    """A subscriber callback that decodes and validates, counts what it drops, and keeps
    any exception in `handler` from killing the Zenoh thread.

    A payload too large or of a foreign encoding is dropped before it is copied or decoded.
    A handler drops a message by raising messages.InvalidMessage (e.g. "epoch-out-of-window"):
    counted like a malformed one. Any other exception is counted ("handler-error") and logged
    with its traceback once per (kind, exception type). `kind` "*" (a subscriber on every
    key): each message is counted under the kind its key names.
    """

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        k = messages.kind_of_key(key) if kind == "*" else kind
        try:
            problem = payload_problem(sample)
            if problem is not None:
                raise problem
            msg = messages.decode_sample(key, sample.payload.to_bytes(), svc.run, dim)
        except messages.InvalidMessage as err:
            svc.counters.drop(k, err, key)
            return
        except Exception as err:  # never let a payload crash the service
            svc.counters.drop(k, messages.InvalidMessage("undecodable", repr(err)), key)
            return
        try:
            handler(msg, sample)
        except messages.InvalidMessage as err:
            svc.counters.drop(msg.kind, err, key)
            return
        except Exception as exc:
            svc.counters.error(msg.kind, "handler-error", exc, key)
            return
        svc.counters.ok(msg.kind)

    return callback
