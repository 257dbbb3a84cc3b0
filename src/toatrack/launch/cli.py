"""`toatrack launch`: the local process runner for the distributed system.

Spawns every process of the node table (`services.topology`) at once: each service waits
for its own peers before it goes ready (the table's `wait_for`), so nothing here waits on a
fixed stage or a fixed time. It then watches the run: a live display (progress, statuses,
late samples, the current position error and range, fusion latency), every child's exit
(a child that dies mid-run is restarted per its node-table restart policy and reported),
liveliness tokens (a service lost mid-run), health replies (a frozen service) and the
recorder (a stalled recorder). When the target has emitted every epoch and the last
estimate is in (cross-checked against fusion's own counters: a forged Estimate proves
nothing), it stops everything: SIGTERM, SIGKILL after a grace period, the recorder last
so its summary and .rrd are complete. Children run in their own process group; each sets
PR_SET_PDEATHSIG itself, exits at once if its parent is not the pid the runner passed in
TOATRACK_PARENT_PID, and watches its parent pid: a killed runner leaves no orphan.

Exit status 0 when the run completed: the target emitted every epoch, fusion estimated the
last epoch, at least 95 % of the epochs were estimated and the recording holds them; 4 when
it completed but its estimates were disrupted (epochs fusion could only predict, or that it
counts as disrupted: named on the last line); 3 when it completed but a service died
mid-run (restarted, see launch.json); otherwise 1 with the reason on stderr; 2: bad flags,
scenario or environment (one line, before anything starts).

Liveness: besides the tokens, the runner asks every service's health queryable twice a
second; a service that stops answering (frozen, hung) is reported at its deadline and,
if it stays so past the hang limit, killed and restarted per its restart policy.

Secure by default: a per-run CA and one certificate per node (OUT/<run>/secure), mutual
TLS on every link, every service a client of the router, which enforces the access policy
derived from the node table (docs/secure.md); `--insecure` runs plain TCP peers.

    toatrack launch example1 --epochs 40 --speed 10 --port 17447 --out runs
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, NoReturn

from .. import messages, security, transport
from ..estimators import default_name, names
from ..scenario import ScenarioError
from ..services.anchor import JITTERS
from .base import EXIT_INCOMPLETE, EXIT_USAGE, RECORD, LaunchError, default_run_id, signal_name
from .plan import DEFAULT_START_MODE, START_BASE_S, START_MODES, START_PER_PROCESS_S
from .runner import Runner

if TYPE_CHECKING:
    from ..console import Console


class OneLineParser(argparse.ArgumentParser):
    """A bad flag is one line on stderr and exit status 2 (no usage block)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} -h)\n")


def _number(kind: type, *, low: float | None = None, high: float | None = None,
            low_open: bool = False, name: str = "value") -> Callable[[str], Any]:
    def parse(text: str) -> Any:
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
    p.add_argument("--start-timeout", "--wait-timeout", dest="start_timeout",
                   type=_number(float, low=0, low_open=True), default=None, metavar="S",
                   help="start-up deadline: every service ready within S seconds (each "
                        "service waits this long for its peers); default "
                        f"({START_BASE_S:g} s + {START_PER_PROCESS_S:g} s per process) times "
                        "the load average per core (1 to 8)")
    p.add_argument("--start-mode", choices=START_MODES, default=DEFAULT_START_MODE,
                   help="how the processes start: 'zygote' (default) forks each service "
                        "from one interpreter that did the shared imports (2-3x faster to "
                        "the first estimate, half the memory); 'parallel' runs a new "
                        "interpreter for each at once; 'staged' stage by stage")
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
    security.add_key_args(p, "--cert-days")  # --cert-days, --ca-key, --observer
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
    from ..console import plain_summary

    return plain_summary(summary)


def _anchor_args(args: argparse.Namespace) -> list[str]:
    out = []
    if args.jitter:
        out += ["--jitter", args.jitter]
    if args.jitter_ms is not None:
        out += ["--jitter-ms", str(args.jitter_ms)]
    return out


def _make_runner(args: argparse.Namespace, console: Console) -> Runner | None:
    """The runner of these flags, or None after one line saying why not."""
    if args.run_id is None:
        run_id = unique_run_id(args.out, default_run_id())
    else:
        run_id = args.run_id
        if (args.out / run_id / RECORD).exists() or (args.out / run_id / "summary.json").exists():
            console.error(f"toatrack launch: {args.out / run_id} holds a run already (choose "
                          "another --run-id)")
            return None
    try:
        return Runner(args.scenario, run_id=run_id, out=args.out, port=args.port,
                      speed=args.speed, epochs=args.epochs, estimator=args.estimator,
                      deadline_ms=args.deadline_ms, overrides=args.overrides,
                      anchor_args=_anchor_args(args),
                      recorder_args=recorder_view_args(args.view, args.connect),
                      log=console.service_line, log_level=args.log_level,
                      grace_s=args.grace, secure=args.secure, secure_mode=args.secure_mode,
                      anchors_per_process=args.anchors_per_process,
                      start_mode=args.start_mode, start_timeout=args.start_timeout,
                      check_port=True, secure_options=security.key_options(args))
    except ScenarioError as exc:
        console.error(f"toatrack launch: bad scenario: {exc}")
    except (ValueError, LaunchError, security.SecurityError) as exc:  # a port in use, ...
        console.error(f"toatrack launch: {exc}")
    return None


def _run(runner: Runner, console: Console) -> None:
    """Start, watch until the end, stop: whatever happens, every process is stopped."""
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


def _finish(runner: Runner, console: Console, args: argparse.Namespace,
            argv: list[str]) -> int:
    """Repair what needs it, judge the run, write launch.json, print the summary."""
    summary = runner.summary()
    notes: list[str] = []
    if runner.t_ready is not None and (runner.recorder_died() or summary is None):
        console.status("repairing the recording")
        notes = runner.recover_recording()
        summary = runner.summary()
    v = runner.verdict(summary)
    rec = runner.record(v.status, v.reason, v.code, argv, disrupted=v.disrupted)
    unwritten = runner.write_record(rec)
    for n in notes:
        console.note(n)
    for problem in (unwritten, runner.log_error):  # a full disk: name what is missing
        if problem:
            console.error(f"toatrack launch: {problem}")
    if summary is None:
        if runner.t_ready is not None:
            console.error(f"toatrack launch: no summary in {runner.run_dir}")
        console.error(f"toatrack launch: run incomplete: {v.reason or 'no summary was written'}")
        return EXIT_INCOMPLETE
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        console.summary(summary, rec)
    console.footer(runner.run_dir, summary, rec)
    if v.line:
        console.error(f"toatrack launch: {v.line}")
    return v.code


def main(argv: list[str] | None = None) -> int:
    from ..console import Console

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    transport.setup_logging("WARNING")
    early: list[int] = []  # a signal before the runner exists (making the keys, say)

    def on_early_signal(signum: int, _frame: FrameType | None) -> None:
        early.append(signum)

    signal.signal(signal.SIGTERM, on_early_signal)
    signal.signal(signal.SIGINT, on_early_signal)
    console = Console(live=not args.quiet, verbose=args.verbose and not args.quiet)
    runner = _make_runner(args, console)
    if runner is None:
        return EXIT_USAGE
    runner.on_warning = console.warn

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        assert runner is not None
        runner.say("launch", f"{signal_name(signum)}: stopping the run")
        runner.stop_signal = signum
        runner.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if early:
        on_signal(early[0], None)
    runner.write_record(runner.record("running", argv=argv))
    _run(runner, console)
    return _finish(runner, console, args, argv)
