"""Plan a run before anything starts: the scenario, the node table and the OS processes
that host it, each process's flags, the run directory and (secure runs) the key material.
Everything that can be refused is refused here (exit status 2, one line)."""

from __future__ import annotations

import os
import time
from pathlib import Path

from .. import messages, security, transport
from ..estimators import default_name
from ..scenario import load_scenario
from ..services import topology
from .base import LaunchError, default_run_id, port_in_use
from .runplan import RunPlan

START_MODES = ("parallel", "staged", "zygote")
# every service forked from one interpreter that did the shared imports (launch.zygote):
# 2-3x faster to the first estimate than "parallel", half the memory (README, start-up)
DEFAULT_START_MODE = "zygote"
# the start-up deadline when none is given: a base plus a share per process, times the
# machine's load per core (two cores at load 14-28 start 21 processes in 30-120 s: a fixed
# 30 s failed launches there), at most LOAD_FACTOR_MAX times
START_BASE_S = 20.0
START_PER_PROCESS_S = 2.0
LOAD_FACTOR_MAX = 8.0


def default_start_timeout(processes: int, load: float | None = None,
                          cpus: int | None = None) -> float:
    """Seconds every service has to go ready (and each service waits for its peers)."""
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
    cpus = cpus or os.cpu_count() or 1
    factor = min(max(1.0, load / cpus), LOAD_FACTOR_MAX)
    return round((START_BASE_S + START_PER_PROCESS_S * processes) * factor)


def make_plan(scenario: str = "example1", *, run_id: str | None = None,
              out: Path | str = "runs", port: int = 7447, speed: float = 5.0,
              epochs: int | None = None, estimator: str | None = None,
              deadline_ms: float | None = None, overrides: list[str] | None = None,
              anchor_args: list[str] | None = None, recorder_args: list[str] | None = None,
              own_router: bool = True, secure: bool = False,
              secure_mode: str = transport.SECURE_CLIENT, anchors_per_process: int = 1,
              start_mode: str = DEFAULT_START_MODE, start_timeout: float | None = None,
              check_port: bool = False, secure_options: dict | None = None) -> RunPlan:
    """The plan of one run; raises ScenarioError, ValueError, LaunchError or
    security.SecurityError for what cannot run (nothing has started then)."""
    t_created = time.time()
    overrides = list(overrides or [])
    sc = load_scenario(scenario, overrides)
    run_id = run_id or default_run_id()
    if not messages.valid_run_id(run_id):
        raise ValueError(f"run id must be letters, digits and '-': {run_id!r}")
    if start_mode not in START_MODES:
        raise ValueError(f"start mode must be one of {', '.join(START_MODES)}: {start_mode!r}")
    out = Path(out)
    router = f"{'tls' if secure else 'tcp'}/127.0.0.1:{int(port)}"
    epochs = sc.epochs if epochs is None else int(epochs)
    estimator = estimator or default_name()
    fusion_args = ["--estimator", estimator]
    if deadline_ms is not None:
        fusion_args += ["--deadline-ms", str(deadline_ms)]
    table = topology.nodes(sc, fusion_args=fusion_args, anchor_args=anchor_args or [],
                           target_args=["--epochs", str(epochs)],
                           recorder_args=["--out", str(out.resolve()), "--epochs", str(epochs),
                                          *(recorder_args or [])],
                           include_runner=True)
    procs = topology.processes(table, int(anchors_per_process))
    if not own_router:  # another run's router on `port` (runs share it by prefix)
        if secure:
            raise ValueError("a secure run needs its own router (its CA and policy)")
        procs = [p for p in procs if not p.node.relays]
    elif check_port and port_in_use(int(port)):
        raise LaunchError(f"port {port} on 127.0.0.1 is in use (choose another --port)")
    run_dir = out / run_id
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        log_file = open(run_dir / "launch.log", "a", buffering=1)  # noqa: SIM115
    except OSError as exc:
        raise LaunchError(f"cannot write the run directory {run_dir}: "
                          f"{exc.strerror or exc}") from None
    secure_dir, secure_s = None, 0.0
    if secure:  # a CA and a certificate per node of this run, and the policy
        t0 = time.perf_counter()
        secure_dir = security.write_run(run_dir / "secure", table, run_id,
                                        router_listen=[router],
                                        peers=secure_mode == transport.SECURE_PEER,
                                        **(secure_options or {}))  # lifetime, CA key,
        # observers (security.key_options)
        secure_s = time.perf_counter() - t0
    timeout = (default_start_timeout(len(procs)) if start_timeout is None
               else float(start_timeout))
    mode = secure_mode if secure else None
    argv = {p.name: process_argv(p.node, scenario=scenario, run_id=run_id, speed=float(speed),
                                 router=router, overrides=overrides, secure_dir=secure_dir,
                                 secure_mode=mode, wait_timeout=timeout)
            for p in procs}
    return RunPlan(t_created, scenario, overrides, sc, run_id, out, run_dir, int(port), router,
                   mode, float(speed), epochs, estimator, start_mode, table, procs, argv,
                   int(anchors_per_process), timeout, secure_dir, secure_s, log_file)


def process_argv(node: topology.Node, *, scenario: str, run_id: str, speed: float,
                 router: str, overrides: list[str], secure_dir: Path | None,
                 secure_mode: str | None, wait_timeout: float) -> list[str]:
    """A process's flags: the node table's (as compose has them), and the run's start-up
    deadline for the services that wait for their peers."""
    argv = topology.service_argv(
        node, scenario=scenario, run_id=run_id, speed=repr(speed), router=router,
        overrides=overrides, secure=None if secure_dir is None else str(secure_dir.resolve()),
        secure_mode=secure_mode)
    if node.relays:
        return argv
    at = len(argv) - len(node.args)  # before the node's own flags, which stay last
    return [*argv[:at], "--wait-timeout", f"{wait_timeout:g}", *argv[at:]]
