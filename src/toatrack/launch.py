"""`toatrack launch`: the local process runner for the distributed system.

Spawns every process of the node table (`services.topology`) at once: each service waits
for its own peers before it goes ready (the table's `wait_for`), so nothing here waits on a
fixed stage or a fixed time. It then watches the run: a live display (progress, statuses,
late samples, the current position error and range, fusion latency), every child's exit
(a child that dies mid-run is restarted per its node-table restart policy and reported),
liveliness tokens (a service lost mid-run) and the recorder (a stalled recorder). When the
target has emitted every epoch and the last estimate is in (cross-checked against fusion's
own counters: a forged Estimate proves nothing), it stops everything: SIGTERM, SIGKILL
after a grace period, the recorder last so its summary and .rrd are complete. Children run
in their own process group; each sets PR_SET_PDEATHSIG itself, exits at once if its parent
is not the pid the runner passed in TOATRACK_PARENT_PID, and watches its parent pid, so a
killed runner leaves no orphan and no bound port.

Exit status 0 when the run completed: the target emitted every epoch, fusion estimated the
last epoch, at least 95 % of the epochs were estimated and the recording holds them; 3 when
it completed but a service died mid-run (restarted, see launch.json); otherwise 1 with the
reason on stderr; 2: bad flags, scenario or environment (one line, before anything starts).

Secure by default: a per-run CA and one certificate per node (OUT/<run>/secure), mutual
TLS on every link, every service a client of the router, which enforces the access policy
derived from the node table (docs/secure.md); `--insecure` runs plain TCP peers.

    toatrack launch example1 --epochs 40 --speed 10 --port 17447 --out runs
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TextIO

import zenoh

from . import messages, security, transport
from .estimators import default_name, names
from .model import TARGET_ID
from .scenario import ScenarioError, load_scenario
from .services import topology
from .services.anchor import JITTERS
from .services.recorder.storage import EXIT_STORAGE  # ops: the recorder's storage fault

MIN_ESTIMATED = 0.95  # fraction of the epochs a completed run has estimates for
RECORDER_GRACE_S = transport.RECORDER_EXIT_DEADLINE_S + 1.0  # SIGTERM -> SIGKILL, recorder
MAX_RESTARTS = 3  # per process and run: a service that keeps dying is left down
LOST_GRACE_S = 1.0  # a liveliness token gone this long (its process alive) is a loss
STALL_EPOCHS = 5  # the recorder this many epochs behind the estimates (and 2 s) is stalled
BEHIND_S = 1.5  # ... for this long without recording anything new
STALL_QUERIES = 4  # ... or silent for 3 s and this many health queries in a row
EXIT_OK, EXIT_INCOMPLETE, EXIT_USAGE, EXIT_RESTARTED = 0, 1, 2, 3
RECORD = "launch.json"  # the runner's own record of a run, beside summary.json


class LaunchError(Exception):
    """An environment problem found before anything starts (port in use, unwritable
    directory): one line for the user, exit status 2."""


def default_run_id() -> str:
    return time.strftime("run-%Y%m%d-%H%M%S")


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_reason(rc: int) -> str:
    """A process's exit status in words: "killed by SIGKILL", "exit status 1"."""
    return f"killed by {signal_name(-rc)}" if rc < 0 else f"exit status {rc}"


@dataclass
class Child:
    spec: topology.ProcessSpec  # how it is started (a group of anchors: the group's node)
    argv: list[str]
    members: tuple[topology.Node, ...] = ()  # the table's nodes it hosts
    proc: subprocess.Popen | None = None
    pump: threading.Thread | None = None
    restarts: int = 0
    history: list[int] = field(default_factory=list)  # pids it ran as
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=6))
    expected_exit: bool = False  # the runner stopped it (not a death)
    handled: int | None = None  # the pid whose death was dealt with
    started_at: float = 0.0
    down_since: float | None = None  # died, not back yet

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def healths(self) -> set[str]:
        return {n.health for n in (self.members or (self.spec,))}


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something listens on host:port (SO_REUSEADDR: a TIME_WAIT is not a use)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def port_listening(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a listener accepts on host:port (a connect: a bind could race the router's)."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


class Runner:
    """Starts, watches and stops one run's processes (also used by the integration tests).

    Every service line goes to DIR/<run>/launch.log prefixed with its process name, and is
    echoed to `log` (default stderr; None: the file only; a callable: called per line).
    Warnings (a service died, restarted, lost; the recorder stalled) go to launch.log, to
    `warnings`, and to `on_warning` if set.

    A child gets its parent-death signal when the *thread* that started it ends (Linux
    PR_SET_PDEATHSIG): start processes (`start`, `restart`, `wait_done`, which restarts
    dead children) from a thread that lives until `shutdown`."""

    def __init__(self, scenario: str = "example1", *, run_id: str | None = None,
                 out: Path | str = "runs", port: int = 7447, speed: float = 5.0,
                 epochs: int | None = None, estimator: str | None = None,
                 deadline_ms: float | None = None, overrides: list[str] | None = None,
                 anchor_args: list[str] | None = None, recorder_args: list[str] | None = None,
                 log: TextIO | None | Literal["stderr"] | Callable[[str], None] = "stderr",
                 log_level: str = "INFO", grace_s: float = 5.0, own_router: bool = True,
                 secure: bool = False, secure_mode: str = transport.SECURE_CLIENT,
                 anchors_per_process: int = 1, start_mode: str = "parallel",
                 supervise: bool = True, check_port: bool = False,
                 secure_options: dict | None = None):
        self.t_created = time.time()
        self.scenario_arg = scenario
        self.overrides = list(overrides or [])
        self.sc = load_scenario(scenario, self.overrides)
        self.run_id = run_id or default_run_id()
        if not messages.valid_run_id(self.run_id):
            raise ValueError(f"run id must be letters, digits and '-': {self.run_id!r}")
        if start_mode not in ("parallel", "staged"):
            raise ValueError(f"start mode must be parallel or staged: {start_mode!r}")
        self.start_mode = start_mode
        self.supervising = supervise
        self.out = Path(out)
        self.run_dir = self.out / self.run_id
        self.port = int(port)
        self.secure_mode = secure_mode if secure else None
        self.router = f"{'tls' if secure else 'tcp'}/127.0.0.1:{self.port}"
        self.speed = float(speed)
        self.epochs = self.sc.epochs if epochs is None else int(epochs)
        self.estimator = estimator or default_name()
        self.grace = float(grace_s)
        self.log_level = log_level
        self.keys = messages.Keys(self.run_id)
        fusion_args = ["--estimator", self.estimator]
        if deadline_ms is not None:
            fusion_args += ["--deadline-ms", str(deadline_ms)]
        self.table = topology.nodes(self.sc, fusion_args=fusion_args,
                                    anchor_args=anchor_args or [],
                                    target_args=["--epochs", str(self.epochs)],
                                    recorder_args=["--out", str(self.out.resolve()),
                                                   "--epochs", str(self.epochs),
                                                   *(recorder_args or [])],
                                    include_runner=True)
        self.anchors_per_process = int(anchors_per_process)
        procs = topology.processes(self.table, self.anchors_per_process)
        if not own_router:  # another run's router on `port` (runs share it by prefix)
            if secure:
                raise ValueError("a secure run needs its own router (its CA and policy)")
            procs = [p for p in procs if not p.node.relays]
        elif check_port and port_in_use(self.port):
            raise LaunchError(f"port {self.port} on 127.0.0.1 is in use (choose another "
                              "--port)")
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._log_file = open(self.run_dir / "launch.log", "a", buffering=1)  # noqa: SIM115
        except OSError as exc:
            raise LaunchError(f"cannot write the run directory {self.run_dir}: "
                              f"{exc.strerror or exc}") from None
        # --secure: a CA and a certificate per node of this run, and the policy
        self.secure_dir: Path | None = None
        self.secure_s = 0.0  # time spent making the key material
        if secure:
            t0 = time.perf_counter()
            self.secure_dir = security.write_run(
                self.run_dir / "secure", self.table, self.run_id,
                router_listen=[self.router], peers=secure_mode == transport.SECURE_PEER,
                **(secure_options or {}))  # lifetime, CA key, observers (security.key_options)
            self.secure_s = time.perf_counter() - t0
        self.children = {p.name: Child(p.node, topology.service_argv(
            p.node, scenario=scenario, run_id=self.run_id, speed=repr(self.speed),
            router=self.router, overrides=self.overrides,
            secure=None if self.secure_dir is None else str(self.secure_dir.resolve()),
            secure_mode=self.secure_mode), members=p.members) for p in procs}
        self.process_of = {n.name: p.name for p in procs for n in p.members}
        self.owner_of = {n.health: p.name for p in procs for n in p.members}
        if log == "stderr":
            log = sys.stderr
        self._echo: Callable[[str], None] | None
        if log is None:
            self._echo = None
        elif callable(log):
            self._echo = log
        else:
            stream = log

            def echo(text: str) -> None:
                stream.write(text + "\n")
                stream.flush()

            self._echo = echo
        self._log_lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self.stop = threading.Event()
        self.stop_signal: int | None = None
        self.estimates: dict[int, messages.EstimateMsg] = {}  # as published by fusion
        self.truth: dict[str, dict[int, list[float]]] = {}
        self.fusion_status: dict = {}
        self.target_status: dict = {}
        self.recorder_status: dict = {}
        self._recorder_seen = 0.0  # when the recorder last answered
        self._recorder_misses = 0  # health queries in a row it did not answer
        self.failure = ""  # why the run did not complete
        self.warnings: list[str] = []
        self.incidents: list[dict] = []  # deaths, restarts, losses, stalls (launch.json)
        self.on_warning: Callable[[str], None] | None = None
        self.phase = "created"
        self.t_start: float | None = None  # start() called
        self.t_ready: float | None = None  # every service ready
        self.t_first_estimate: float | None = None
        self.t_clock: float | None = None  # the target's clock started (first truth)
        self._alive: set[str] = set()  # liveliness tokens up (service/id)
        self._gone: dict[str, float] = {}  # token lost at (not yet reported)
        self._reported_lost: set[str] = set()
        self._stopping: set[str] = set()  # services that announced a planned stop
        self._stall_reported = False
        self._behind: tuple[float, object] | None = None  # (since, recorder's last estimate)
        self._subs: list = []
        self._poller: threading.Thread | None = None
        self._stopping_fatal = ""  # a death that ends the run (the clock, no restarts left)
        self.log_error: str | None = None  # launch.log could not be written (ops: 15.4)

    # -- output
    def say(self, name: str, line: str) -> None:
        text = f"[{name}] {line.rstrip()}"
        with self._log_lock:
            if not self._log_file.closed and self.log_error is None:
                try:
                    self._log_file.write(text + "\n")
                except OSError as exc:  # a full disk: the log stops, the run goes on
                    self.log_error = f"launch.log incomplete ({exc.strerror or exc})"
            if self._echo is not None:
                self._echo(text)

    def warn(self, text: str, **incident) -> None:
        self.say("launch", f"WARNING: {text}")
        self.warnings.append(text)
        if incident:
            self.incidents.append({"t": round(time.time() - (self.t_start or self.t_created), 3),
                                   "epoch": self.current_epoch(), "text": text, **incident})
        if self.on_warning is not None:
            try:
                self.on_warning(text)
            except Exception:
                pass

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None  # start_child opens it as a pipe
        for raw in iter(proc.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            child.tail.append(line)
            self.say(child.name, line)
        proc.stdout.close()

    # -- processes
    def command(self, name: str) -> list[str]:
        c = self.children[name]
        return [*topology.module_command(c.spec, sys.executable), *c.argv]

    def start_child(self, name: str, extra: list[str] | None = None) -> subprocess.Popen:
        c = self.children[name]
        # no preexec_fn: this process has threads (pumps, Zenoh), so nothing may run between
        # fork and exec; the child sets PR_SET_PDEATHSIG itself and checks its parent is us
        env = dict(os.environ, TOATRACK_LOG=self.log_level, PYTHONUNBUFFERED="1",
                   **{transport.PARENT_PID_ENV: str(os.getpid())})
        proc = subprocess.Popen(self.command(name) + list(extra or []), stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        c.proc = proc
        c.expected_exit = False
        c.started_at = time.time()
        c.history.append(proc.pid)
        c.pump = threading.Thread(target=self._pump, args=(c, proc), daemon=True)
        c.pump.start()
        return proc

    def restart(self, name: str, extra: list[str] | None = None) -> subprocess.Popen:
        c = self.children[name]
        if c.proc is not None and c.proc.poll() is None:
            self._terminate([c])
        elif c.proc is not None:
            c.handled = c.proc.pid  # a death the caller handles itself
        c.restarts += 1
        return self.start_child(name, extra)

    def pids(self) -> list[int]:
        return [pid for c in self.children.values() for pid in c.history]

    def alive(self, name: str) -> bool:
        p = self.children[name].proc
        return p is not None and p.poll() is None

    # -- zenoh side
    def open_session(self) -> None:
        me = next(n for n in self.table if not n.process)
        ident = transport.secure_identity(self.secure_dir, me.service, me.ident)
        listen = None if ident is not None else [transport.DEFAULT_LISTEN]
        self.session = zenoh.open(transport.zenoh_config(
            "peer", [self.router], listen, secure=ident,
            secure_mode=self.secure_mode or transport.SECURE_CLIENT))

        def decoded(sample: zenoh.Sample):
            if transport.payload_problem(sample) is not None:
                return None
            try:
                return messages.decode_sample(str(sample.key_expr),
                                              sample.payload.to_bytes(), self.run_id,
                                              self.sc.dimension)
            except messages.InvalidMessage:
                return None

        def on_estimate(sample: zenoh.Sample) -> None:
            msg = decoded(sample)
            if msg is None or not 0 <= msg.epoch < self.epochs:
                return  # a spoofed epoch beyond the run is not progress
            if self.t_first_estimate is None:
                self.t_first_estimate = time.time()
            self.estimates[msg.epoch] = msg

        def on_truth(sample: zenoh.Sample) -> None:
            msg = decoded(sample)
            if msg is None or not 0 <= msg.epoch < self.epochs:
                return
            if self.t_clock is None and msg.emitter == TARGET_ID:
                self.t_clock = time.time()
            self.truth.setdefault(msg.emitter, {})[msg.epoch] = list(msg.position)

        def on_alive(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                pk = messages.parse_key(key)
            except messages.InvalidMessage:
                leaving = messages.announced_stop(key)
                if leaving is not None and sample.kind == zenoh.SampleKind.PUT:
                    self._stopping.add(leaving)
                return
            who = f"{pk.service}/{pk.ident}"
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(who)
                self._gone.pop(who, None)
                self._stopping.discard(who)  # back (restarted)
            else:
                self._alive.discard(who)
                self._gone.setdefault(who, time.time())

        self._subs = [
            self.session.declare_subscriber(self.keys.estimate_all(), on_estimate),
            self.session.declare_subscriber(self.keys.truth_all(), on_truth),
            self.session.liveliness().declare_subscriber(self.keys.health_all(), on_alive,
                                                        history=True),
        ]
        self._poller = threading.Thread(target=self._poll_health, daemon=True,
                                        name="health-poll")
        self._poller.start()

    def _poll_health(self) -> None:
        """The recorder's health twice a second (a stall shows within seconds), fusion's
        once a second, the target's near the end (the truth gives its epoch meanwhile); the
        completion check asks fusion itself when it needs a fresher answer."""
        tick = 0
        while self.session is not None and self.phase not in ("stopping", "stopped"):
            if tick % 2 == 0:
                self.query_fusion()
            if self.current_epoch() >= self.epochs - 1 or not self.alive("target"):
                self.target_status = self._query("target") or self.target_status
            rec = self._query("recorder")
            if rec:
                self.recorder_status = rec
                self._recorder_seen = time.time()
                self._recorder_misses = 0
            else:
                self._recorder_misses += 1
            tick += 1
            if self.stop.wait(0.5):
                return

    def tokens(self) -> set[str]:
        """service/id of every liveliness token of the run."""
        out: set[str] = set()
        if self.session is None:  # not open yet: nobody can be asked
            return out
        try:
            for rep in self.session.liveliness().get(self.keys.health_all(), timeout=0.5):
                if rep.ok is None:
                    continue
                try:
                    pk = messages.parse_key(str(rep.ok.key_expr))
                except messages.InvalidMessage:
                    continue  # "<health key>/stopping": not a service of its own
                out.add(f"{pk.service}/{pk.ident}")
        except Exception:
            pass
        return out

    def ready_count(self) -> tuple[int, int]:
        want = {h for c in self.children.values() for h in c.healths}
        return len(want & self._alive), len(want)

    def wait_ready(self, names: list[str], timeout: float = 60.0,
                   progress: Callable[[dict], None] | None = None) -> bool:
        want = {h for n in names for h in self.children[n].healths}
        deadline = time.time() + timeout
        next_query = 0.0
        while not self.stop.is_set() and time.time() < deadline:
            if want <= self._alive:
                return True
            if time.time() >= next_query:  # the subscriber's history may trail: ask
                got = self.tokens()
                self._alive |= got
                if want <= self._alive:
                    return True
                next_query = time.time() + 1.0
            dead = [n for n in names if not self.alive(n)]
            if dead:
                c = self.children[dead[0]]
                assert c.proc is not None  # called on started children only
                last = next((ln for ln in reversed(c.tail) if ln.strip()), "")
                why = f"{c.name} exited before it was ready ({exit_reason(c.proc.returncode)})"
                self.failure = why + (f": {_strip_log_prefix(last)}" if last else "")
                self.say("launch", self.failure)
                return False
            self._report(progress)
            self.stop.wait(0.05)
        if not self.stop.is_set():
            missing = sorted(want - self._alive)
            self.failure = (f"not ready within {timeout:g} s: {', '.join(missing[:6])}"
                            + (" ..." if len(missing) > 6 else ""))
        return False

    def _query(self, service: str, ident: str = "0") -> dict | None:
        if self.session is None:  # not open yet: nobody can be asked
            return None
        try:
            for rep in self.session.get(self.keys.health(service, ident), timeout=0.3,
                                        consolidation=transport.NO_CONSOLIDATION):
                if rep.ok is not None:
                    return messages.unpack(rep.ok.payload.to_bytes())
        except Exception:
            pass
        return None

    def query_fusion(self) -> dict:
        self.fusion_status = self._query("fusion") or self.fusion_status
        return self.fusion_status

    def target_finished(self) -> bool:
        """The target emitted every epoch: it exited 0, or it is lingering in state done."""
        proc = self.children["target"].proc
        if proc is None:
            return False
        if proc.poll() is not None:
            return proc.returncode == 0
        if self.target_status.get("state") != "done" and self.session is not None:
            self.target_status = self._query("target") or self.target_status
        return self.target_status.get("state") == "done"

    # -- the run
    def start(self, ready_timeout: float = 60.0,
              progress: Callable[[dict], None] | None = None) -> bool:
        """Spawn every process (the router first, the rest at once: each waits for its own
        peers) and wait until every service's liveliness token is up. False (with
        `failure`) when one exits first, the timeout passes or a stop was requested."""
        self.t_start = time.time()
        self.phase = "starting"
        self.say("launch", f"run {self.run_id}: {len(self.children)} processes, router "
                           f"{self.router}, {self.epochs} epochs at {self.speed:g}x "
                           f"({self.start_mode} start)")
        ok = not self.stop.is_set() and (
            self._start_parallel if self.start_mode == "parallel" else self._start_staged)(
            ready_timeout, progress)
        if ok:
            self.t_ready = time.time()
            self.phase = "running"
            self.say("launch", f"every service ready in {self.t_ready - self.t_start:.2f} s")
        elif self.stop.is_set():
            k, n = self.ready_count()
            self.failure = (f"stopped by {signal_name(self.stop_signal or 15)} during start-up "
                            f"({k} of {n} services ready)")
        return ok

    def _start_parallel(self, timeout: float, progress) -> bool:
        # Everyone links to the router, so it goes first and has the CPU to itself (on two
        # cores, twenty importing processes would starve it) beside fusion, whose import and
        # solver warm-up is the longest; the rest start once the router listens (its port
        # polled, no fixed wait), the clock last.
        order = sorted(self.children, key=lambda n: (not self.children[n].spec.relays,
                                                     self.children[n].spec.clock,
                                                     self.children[n].spec.service
                                                     not in ("fusion", "recorder")))
        early = [n for n in order if self.children[n].spec.relays
                 or self.children[n].spec.service == "fusion"]
        for n in early:
            self.start_child(n)
        routers = [n for n in early if self.children[n].spec.relays]
        end = time.time() + timeout
        while routers and not self.stop.is_set() and time.time() < end:
            if port_listening(self.port):
                break
            if not self.alive(routers[0]):
                return self.wait_ready(routers, 0.1)  # says why it exited
            self.stop.wait(0.02)
            self._report(progress)
        for n in order:
            if self.stop.is_set():
                return False
            if n not in early:
                self.start_child(n)
        try:
            self.open_session()  # a client's open waits for the router to listen
        except Exception as exc:
            self.failure = f"the runner's session did not open: {exc}"
            return False
        return self.wait_ready(list(self.children), timeout, progress)

    def _start_staged(self, timeout: float, progress) -> bool:
        """The former start: stage by stage, each once the previous one's tokens are up
        (kept to measure what the parallel start gains: benchmarks/reliability.py)."""
        for i, stage in enumerate(sorted({c.spec.stage for c in self.children.values()})):
            names = [n for n, c in self.children.items() if c.spec.stage == stage]
            for n in names:
                self.start_child(n)
            if i == 0:
                try:
                    self.open_session()
                except Exception as exc:
                    self.failure = f"the runner's session did not open: {exc}"
                    return False
            if not self.wait_ready(names, timeout, progress):
                return False
        return True

    def current_epoch(self) -> int:
        """The latest epoch the target emitted, as far as the runner knows (-1: none)."""
        e = self.target_status.get("epoch")
        truth = max(self.truth.get(TARGET_ID, {}), default=-1)
        return max(truth, e if isinstance(e, int) and not isinstance(e, bool) else -1)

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

    # -- supervision
    def supervise(self) -> None:
        """Notice children that died, restart them per their restart policy, report
        services lost mid-run (token gone, process alive) and a stalled recorder."""
        if not self.supervising or self.phase != "running":
            return
        now = time.time()
        for c in self.children.values():
            if c.proc is None or c.expected_exit:
                continue
            rc = c.proc.poll()
            if rc is None:
                if c.down_since is not None and c.healths <= self._alive:
                    self.say("launch", f"{c.name} is back ({now - c.down_since:.1f} s down)")
                    for inc in reversed(self.incidents):
                        if inc.get("process") == c.name and "back_after_s" not in inc:
                            inc["back_after_s"] = round(now - c.down_since, 3)
                            inc["back_at_epoch"] = self.current_epoch()
                            break
                    c.down_since = None
                continue
            if c.handled == c.proc.pid:
                continue
            c.handled = c.proc.pid
            if c.spec.clock and rc == 0:
                continue  # the target ends the run by exiting 0
            self._on_death(c, rc)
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
        self._check_recorder(now)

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
        last = next((ln for ln in reversed(c.tail) if ln.strip()), "")
        if c.spec.service == "recorder" and rc == EXIT_STORAGE:
            # ops, issue 15.4: a full disk (or another write error) ended the recording;
            # a restart would meet the same disk: the run ends, the recorder's line says why
            line = _strip_log_prefix(last).split(": ", 1)[-1]
            self.incidents.append({"t": round(time.time() - (self.t_start or self.t_created), 3),
                                   "epoch": self.current_epoch(), "kind": "storage-error",
                                   "process": c.name, "exit": why, "last_line": line,
                                   "restarted": False})
            c.down_since = time.time()
            self._stopping_fatal = f"the recorder stopped: {line}"
            return
        restart = policy == topology.ALWAYS or (policy == topology.ON_FAILURE and rc != 0)
        detail = {"kind": "died", "process": c.name, "exit": why, "policy": policy,
                  "last_line": _strip_log_prefix(last)}
        if rc == 0 and not restart:  # it stopped cleanly (asked to): a planned stop
            self.say("launch", f"{c.name} stopped (exit status 0) at epoch "
                               f"{self.current_epoch()}: not restarted (restart policy {policy})")
            self.incidents.append({"t": round(time.time() - (self.t_start or self.t_created), 3),
                                   "epoch": self.current_epoch(), **detail, "kind": "stopped",
                                   "restarted": False})
            c.down_since = time.time()
            return
        if restart and c.restarts < MAX_RESTARTS:
            self.warn(f"{c.name} died ({why}) at epoch {self.current_epoch()}: restarting "
                      f"(restart policy {policy})", **detail, restarted=True)
            c.down_since = time.time()
            self.restart(c.name)
            return
        note = (f"not restarted (restart policy {policy})" if not restart else
                f"not restarted again ({c.restarts} restarts)")
        self.warn(f"{c.name} died ({why}) at epoch {self.current_epoch()}: {note}", **detail,
                  restarted=False)
        c.down_since = time.time()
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

    def wait_done(self, progress: Callable[[dict], None] | None = None,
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
        self.failure = self.incomplete()
        self._report(progress)
        return not self.failure

    def _report(self, progress: Callable[[dict], None] | None) -> None:
        """Hand the display its figures; a display that fails never stops the run."""
        if progress is None:
            return
        try:
            progress(self.stats())
        except Exception as exc:  # logged once
            if not getattr(self, "_report_failed", False):
                self._report_failed = True
                self.say("launch", f"the live display failed: {exc!r}")

    def _last_estimate_trusted(self) -> bool:
        """The last epoch's estimate is in, and fusion's own counters say it made it (a
        single Estimate on the wire, forged in an insecure run, proves nothing)."""
        if self.epochs - 1 not in self.estimates:
            return False
        if not self.fusion_status and self.session is None:
            return True  # nothing to cross-check with (no session: a unit test)

        def made_it(st: dict) -> bool:
            last = st.get("last_epoch")
            return isinstance(last, int) and last >= self.epochs - 1

        if made_it(self.fusion_status):
            return True
        return self.session is not None and made_it(self.query_fusion())

    def estimated(self) -> int:
        """Epochs estimated: the runner's count, capped by fusion's own where it is known."""
        n = len([j for j in self.estimates if 0 <= j < self.epochs])
        k = self.fusion_status.get("estimated")
        if not isinstance(k, int) or isinstance(k, bool):
            return n
        # a restarted fusion counts its own estimates, plus the epochs its predecessor
        # estimated up to the track it resumed from
        inh = self.fusion_status.get("inherited", 0)
        if isinstance(inh, int) and not isinstance(inh, bool) and inh > 0:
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

    def _terminate(self, children: list[Child], grace: float | None = None) -> None:
        grace = self.grace if grace is None else grace
        for c in children:
            c.expected_exit = True
        live = [(c, c.proc) for c in children if c.proc is not None and c.proc.poll() is None]
        for _, proc in live:
            _signal_group(proc.pid, signal.SIGTERM)
        end = time.time() + grace
        for c, proc in live:
            try:
                proc.wait(timeout=max(0.0, end - time.time()))
            except subprocess.TimeoutExpired:
                self.say("launch", f"{c.name} ignored SIGTERM for {grace:g} s: SIGKILL")
                _signal_group(proc.pid, signal.SIGKILL)
                proc.wait()
        for c in children:
            # kill leftovers in the group (a child's own children), then reap
            if c.proc is not None:
                _signal_group(c.proc.pid, signal.SIGKILL)
            if c.pump is not None:
                c.pump.join(timeout=1.0)

    def _close_session(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None

    def shutdown(self) -> None:
        """Stop every process in the node table's stop groups (topology.stop_groups: the
        producers together, then the recorder, which drains and writes, the router last)."""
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
        if self._poller is not None:
            self._poller.join(timeout=2.0)
        self.phase = "stopped"
        with self._log_lock:
            try:
                self._log_file.close()
            except OSError as exc:  # its last lines could not be flushed (a full disk)
                self.log_error = self.log_error or f"launch.log incomplete ({exc.strerror})"

    def summary(self) -> dict | None:
        path = self.run_dir / "summary.json"
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text())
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

    def record(self, status: str, reason: str = "", exit_status: int | None = None,
               argv: list[str] | None = None) -> dict:
        """launch.json: the runner's own account of the run (the catalogue reads it)."""

        def rel(t):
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
            "argv": argv,
        }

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


def _strip_log_prefix(line: str) -> str:
    """'2026-... ERROR toatrack.fusion: boom' -> 'ERROR toatrack.fusion: boom'."""
    parts = line.split(" ", 2)
    if len(parts) == 3 and parts[0][:2].isdigit() and ":" in parts[1]:
        return parts[2]
    return line


# ----------------------------------------------------------------- recording recovery


def recover_recording(run_dir: Path) -> str:
    """Repair every segment of a run's recording that fails verification and rebuild
    summary.json and summary.png from the recording alone (issue 7 item 5)."""
    from .services.recorder.rebuild import rebuild

    try:
        s = rebuild(run_dir, write=True, png=True, repair=True)
    except Exception as exc:
        return f"could not rebuild summary.json from the recording: {str(exc).splitlines()[0]}"
    rec = s.get("recording", {})
    fixed = rec.get("repaired") or []
    return ("rebuilt summary.json from the recording"
            + (f" (repaired {', '.join(map(str, fixed))})" if fixed else ""))


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


# --------------------------------------------------------------------------- flags


class OneLineParser(argparse.ArgumentParser):
    """A bad flag is one line on stderr and exit status 2 (no usage block)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} -h)\n")


def _number(kind, *, low=None, high=None, low_open=False, name="value"):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        if low is not None and (v <= low if low_open else v < low):
            raise argparse.ArgumentTypeError(
                f"must be {'>' if low_open else '>='} {low:g}, got {text}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {text}")
        return v

    parse.__name__ = name
    return parse


def _run_id(text: str) -> str:
    if not messages.valid_run_id(text):
        raise argparse.ArgumentTypeError(f"letters, digits and '-' only, got {text!r}")
    return text


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="toatrack launch", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="example1")
    p.add_argument("--epochs", type=_number(int, low=1, high=messages.MAX_EPOCH - 1),
                   default=None, help="default: the scenario's")
    p.add_argument("--run-id", type=_run_id, default=None, help="default: run-<timestamp>")
    p.add_argument("--out", type=Path, default=Path("runs"))
    p.add_argument("--estimator", default=default_name(), choices=names(),
                   help="fusion's estimator (default %(default)s)")
    p.add_argument("--speed", type=_number(float, low=0, low_open=True, high=1000), default=5.0,
                   help="real-time factor (1 = real time; > 0, <= 1000)")
    p.add_argument("--port", type=_number(int, low=1, high=65535), default=7447,
                   help="router port on 127.0.0.1")
    p.add_argument("--deadline-ms", type=_number(float, low=0, low_open=True), default=None,
                   help="fusion deadline after an epoch's first sample (default 40%% of an "
                        "epoch's wall time)")
    p.add_argument("--jitter", choices=JITTERS, default=None,
                   help="anchors' delay distribution (default lognormal)")
    p.add_argument("--jitter-ms", type=_number(float, low=0), default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE", help="scenario override (repeatable)")
    p.add_argument("--anchors-per-process", type=_number(int, low=1), default=1, metavar="N",
                   help="host N anchors in each anchor process (each with its own session "
                        "and identity; default 1: one process per anchor, as compose does)")
    p.add_argument("--log-level", default="INFO", help="services' log level")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="echo the services' log lines (always in OUT/<run>/launch.log)")
    p.add_argument("--quiet", action="store_true",
                   help="no live display and no log echo: warnings and the summary only")
    p.add_argument("--grace", type=_number(float, low=0), default=5.0,
                   help="SIGTERM -> SIGKILL (s)")
    p.add_argument("--json", action="store_true",
                   help="print the whole summary.json instead of the short table")
    p.add_argument("--view", action="store_true",
                   help="the recorder also streams the run to a Rerun viewer it spawns")
    p.add_argument("--connect", metavar="URL", default=None,
                   help="the recorder also streams the run to the Rerun viewer at URL "
                        "(e.g. rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--secure", dest="secure", action="store_true", default=True,
                   help="the default: mutual TLS on every link and per-role access control, "
                        "a CA and a certificate per service under OUT/<run>/secure "
                        "(docs/secure.md)")
    p.add_argument("--insecure", dest="secure", action="store_false",
                   help="plain TCP peers, no authentication: anyone on the network can "
                        "publish into the run (for tools that attach without a certificate)")
    p.add_argument("--secure-mode", choices=transport.SECURE_MODES,
                   default=transport.SECURE_CLIENT,
                   help="secure runs: every service a client of the router, which enforces "
                        "the policy (default), or peers that mesh, each enforcing it (they "
                        "survive a router loss; slower start, more CPU)")
    security.add_key_args(p, "--cert-days")  # --cert-days, --ca-key, --observer (ops)
    return p


# the recorder's live-viewing flags (`--view`; `--connect-viewer URL`: its `-e/--connect`
# is Zenoh's)
def recorder_view_args(view: bool, connect: str | None) -> list[str]:
    out = ["--view"] if view else []
    if connect:
        out += ["--connect-viewer", connect]
    return out


def unique_run_id(out: Path, base: str) -> str:
    """The default run id, made unique in OUT (two launches in one second)."""
    rid, i = base, 2
    while (out / rid).exists():
        rid, i = f"{base}-{i}", i + 1
    return rid


def format_summary(summary: dict) -> str:
    """The plain summary (kept for callers; the console renders it for a terminal)."""
    from .console import plain_summary

    return plain_summary(summary)


def main(argv: list[str] | None = None) -> int:
    from .console import Console

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    anchor_args = []
    if args.jitter:
        anchor_args += ["--jitter", args.jitter]
    if args.jitter_ms is not None:
        anchor_args += ["--jitter-ms", str(args.jitter_ms)]
    transport.setup_logging("WARNING")
    early: list[int] = []  # a signal before the runner exists (making the keys, say)

    def on_early_signal(signum, _frame):
        early.append(signum)

    signal.signal(signal.SIGTERM, on_early_signal)
    signal.signal(signal.SIGINT, on_early_signal)
    console = Console(live=not args.quiet, verbose=args.verbose and not args.quiet)
    if args.run_id is None:
        run_id = unique_run_id(args.out, default_run_id())
    else:
        run_id = args.run_id
        if (args.out / run_id / RECORD).exists() or (args.out / run_id / "summary.json").exists():
            console.error(f"toatrack launch: {args.out / run_id} holds a run already (choose "
                          "another --run-id)")
            return EXIT_USAGE
    try:
        runner = Runner(args.scenario, run_id=run_id, out=args.out, port=args.port,
                        speed=args.speed, epochs=args.epochs, estimator=args.estimator,
                        deadline_ms=args.deadline_ms, overrides=args.overrides,
                        anchor_args=anchor_args,
                        recorder_args=recorder_view_args(args.view, args.connect),
                        log=console.service_line, log_level=args.log_level,
                        grace_s=args.grace, secure=args.secure, secure_mode=args.secure_mode,
                        anchors_per_process=args.anchors_per_process, check_port=True,
                        secure_options=security.key_options(args))
    except ScenarioError as exc:
        console.error(f"toatrack launch: bad scenario: {exc}")
        return EXIT_USAGE
    except (ValueError, LaunchError) as exc:  # e.g. a port in use, an unwritable --out
        console.error(f"toatrack launch: {exc}")
        return EXIT_USAGE
    except security.SecurityError as exc:
        console.error(f"toatrack launch: {exc}")
        return EXIT_USAGE
    runner.on_warning = console.warn

    def on_signal(signum, _frame):
        runner.say("launch", f"{signal_name(signum)}: stopping the run")
        runner.stop_signal = signum
        runner.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if early:
        on_signal(early[0], None)
    runner.write_record(runner.record("running", argv=argv))
    console.begin(runner.run_id, runner.sc.name, runner.estimator, runner.epochs, runner.speed)
    try:
        if runner.start(progress=console.update):
            runner.wait_done(progress=console.update)
        else:
            runner.failure = runner.failure or "the services did not all start"
    finally:
        console.update(runner.stats(), final=True)
        console.end()
        console.status("stopping the services")
        runner.shutdown()
    summary = runner.summary()
    notes: list[str] = []
    if runner.t_ready is not None and (runner.recorder_died() or summary is None):
        console.status("repairing the recording")
        notes = runner.recover_recording()
        summary = runner.summary()
    reason = runner.failure
    if not reason and runner.t_ready is not None:
        reason = runner.check_recording(summary)
    restarted = any(i.get("kind") == "died" for i in runner.incidents)
    status = ("incomplete" if reason else "completed")
    code = EXIT_INCOMPLETE if reason else (EXIT_RESTARTED if restarted else EXIT_OK)
    unwritten = runner.write_record(runner.record(status, reason, code, argv))
    rec = runner.record(status, reason, code, argv)
    for n in notes:
        console.note(n)
    for problem in (unwritten, runner.log_error):  # a full disk: name what is missing
        if problem:
            console.error(f"toatrack launch: {problem}")
    if summary is None:
        if runner.t_ready is not None:
            console.error(f"toatrack launch: no summary in {runner.run_dir}")
        console.error(f"toatrack launch: run incomplete: {reason or 'no summary was written'}")
        return EXIT_INCOMPLETE
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        console.summary(summary, rec)
    console.footer(runner.run_dir, summary, rec)
    if reason:
        console.error(f"toatrack launch: run incomplete: {reason}")
    elif restarted:
        console.error("toatrack launch: run completed, but services died and were restarted "
                      f"(see {runner.run_dir / RECORD})")
    return code


if __name__ == "__main__":
    sys.exit(main())
