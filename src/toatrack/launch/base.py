"""What every part of the runner shares: the exit codes and limits, a child process's
record, the run's state (what the runner knows) and its output (launch.log, warnings)."""

from __future__ import annotations

import collections
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TextIO

from .. import messages, transport
from ..model import TARGET_ID
from ..services import topology

if TYPE_CHECKING:
    import zenoh

    from .runplan import RunPlan
    from .zygote import Zygote

MIN_ESTIMATED = 0.95  # fraction of the epochs a completed run has estimates for
RECORDER_GRACE_S = transport.RECORDER_EXIT_DEADLINE_S + 1.0  # SIGTERM -> SIGKILL, recorder
MAX_RESTARTS = 3  # per process and run: a service that keeps dying is left down
LOST_GRACE_S = 1.0  # a liveliness token gone this long (its process alive) is a loss
STALL_EPOCHS = 5  # the recorder this many epochs behind the estimates (and 2 s) is stalled
BEHIND_S = 1.5  # ... for this long without recording anything new
STALL_QUERIES = 4  # ... or silent for 3 s and this many health queries in a row
# exit statuses of `toatrack launch` (README, "Contracts beyond design.md")
EXIT_OK, EXIT_INCOMPLETE, EXIT_USAGE, EXIT_RESTARTED, EXIT_DISRUPTED = 0, 1, 2, 3, 4
RECORD = "launch.json"  # the runner's own record of a run, beside summary.json

Progress = Callable[[dict], None]  # the live display's update


class LaunchError(Exception):
    """An environment problem found before anything starts (port in use, unwritable
    directory): one line for the user, exit status 2."""


class Proc(Protocol):
    """What the runner needs of a child process: subprocess.Popen, or a process forked by
    the zygote (launch.zygote.ForkedProc)."""

    pid: int
    returncode: int | None

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...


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


def strip_log_prefix(line: str) -> str:
    """'2026-... ERROR toatrack.fusion: boom' -> 'ERROR toatrack.fusion: boom'."""
    parts = line.split(" ", 2)
    if len(parts) == 3 and parts[0][:2].isdigit() and ":" in parts[1]:
        return parts[2]
    return line


def signal_group(pid: int, sig: int) -> None:
    """Signal a child's process group (it runs in its own session), else the child."""
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """A process's user + system CPU time so far (from /proc; None if it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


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


@dataclass
class Child:
    """One OS process of the run, across its restarts."""

    spec: topology.ProcessSpec  # how it is started (a group of anchors: the group's node)
    argv: list[str]
    members: tuple[topology.Node, ...] = ()  # the table's nodes it hosts
    proc: Proc | None = None
    pump: threading.Thread | None = None
    restarts: int = 0
    history: list[int] = field(default_factory=list)  # pids it ran as
    tail: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=6))
    expected_exit: bool = False  # the runner stopped it (not a death)
    handled: int | None = None  # the pid whose death was dealt with
    started_at: float = 0.0
    down_since: float | None = None  # died, not back yet
    start_cpu_s: float | None = None  # CPU seconds it had spent when it went ready

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def healths(self) -> set[str]:
        return {n.health for n in (self.members or (self.spec,))}

    def last_line(self) -> str:
        """Its last non-empty output line, without the log prefix."""
        return strip_log_prefix(next((ln for ln in reversed(self.tail) if ln.strip()), ""))


def _echo_of(log: TextIO | None | str | Callable[[str], None]) -> Callable[[str], None] | None:
    """Where service lines are echoed: a stream, a callable, or nowhere (None)."""
    if log is None:
        return None
    if log == "stderr":
        import sys

        log = sys.stderr
    if callable(log):
        return log
    stream: Any = log

    def echo(text: str) -> None:
        stream.write(text + "\n")
        stream.flush()

    return echo


class RunState:
    """The run as the runner knows it (filled by the parts below), and its output."""

    def __init__(self, plan: RunPlan,
                 log: TextIO | None | str | Callable[[str], None] = "stderr",
                 log_level: str = "INFO", grace_s: float = 5.0, supervise: bool = True) -> None:
        self.plan = plan
        self.t_created = plan.t_created
        self.scenario_arg, self.overrides, self.sc = plan.scenario_arg, plan.overrides, plan.sc
        self.run_id, self.out, self.run_dir = plan.run_id, plan.out, plan.run_dir
        self.port, self.router, self.secure_mode = plan.port, plan.router, plan.secure_mode
        self.speed, self.epochs, self.estimator = plan.speed, plan.epochs, plan.estimator
        self.start_mode, self.table = plan.start_mode, plan.table
        self.anchors_per_process = plan.anchors_per_process
        self.secure_dir, self.secure_s = plan.secure_dir, plan.secure_s
        self.start_timeout = plan.start_timeout
        self.keys = messages.Keys(self.run_id)
        self.grace = float(grace_s)
        self.log_level = log_level
        self.supervising = supervise
        self.children = {p.name: Child(p.node, plan.argv[p.name], members=p.members)
                         for p in plan.procs}
        self.process_of = {n.name: p.name for p in plan.procs for n in p.members}
        self.owner_of = {n.health: p.name for p in plan.procs for n in p.members}
        self._log_file = plan.log_file
        self._echo = _echo_of(log)
        self._log_lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self.stop = threading.Event()
        self.stop_signal: int | None = None
        self.estimates: dict[int, messages.EstimateMsg] = {}  # as published by fusion
        self.truth: dict[str, dict[int, list[float]]] = {}
        self.fusion_status: dict = {}
        self.target_status: dict = {}
        self.recorder_status: dict = {}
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
        self._stopping_fatal = ""  # a death that ends the run (the clock, no restarts left)
        self.log_error: str | None = None  # launch.log could not be written (a full disk)
        self.zygote: Zygote | None = None  # start mode "zygote": the services' forker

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

    def elapsed(self) -> float:
        """Seconds since start() (or since the runner was made)."""
        return round(time.time() - (self.t_start or self.t_created), 3)

    def warn(self, text: str, **incident: Any) -> None:
        self.say("launch", f"WARNING: {text}")
        self.warnings.append(text)
        if incident:
            self.incidents.append({"t": self.elapsed(), "epoch": self.current_epoch(),
                                   "text": text, **incident})
        if self.on_warning is not None:
            try:
                self.on_warning(text)
            except Exception:
                pass

    def current_epoch(self) -> int:
        """The latest epoch the target emitted, as far as the runner knows (-1: none)."""
        e = self.target_status.get("epoch")
        truth = max(self.truth.get(TARGET_ID, {}), default=-1)
        return max(truth, e if isinstance(e, int) and not isinstance(e, bool) else -1)

    # -- the children
    def pids(self) -> list[int]:
        """Every process the run started (the zygote's too)."""
        zygote = self.zygote.proc if self.zygote is not None else None
        return ([pid for c in self.children.values() for pid in c.history]
                + ([zygote.pid] if zygote is not None else []))

    def alive(self, name: str) -> bool:
        p = self.children[name].proc
        return p is not None and p.poll() is None

    def ready_count(self) -> tuple[int, int]:
        want = {h for c in self.children.values() for h in c.healths}
        return len(want & self._alive), len(want)

    def _report(self, progress: Progress | None) -> None:
        """Hand the display its figures; a display that fails never stops the run."""
        if progress is None:
            return
        try:
            progress(self.stats())
        except Exception as exc:  # logged once
            if not getattr(self, "_report_failed", False):
                self._report_failed = True
                self.say("launch", f"the live display failed: {exc!r}")

    def stats(self) -> dict:  # the figures of the live display (report.Reporter)
        raise NotImplementedError
