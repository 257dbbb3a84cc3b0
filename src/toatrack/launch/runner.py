"""`Runner`: one run's processes, from plan to report (also used by the tests and the
benchmarks). Its parts, one module each, each building on the one before:

    plan.py       what runs (scenario, node table, processes, flags, keys), before anything starts
    watch.py      the runner's Zenoh session: estimates, truth, tokens, health replies
    stop.py       SIGTERM, SIGKILL after the grace, in the node table's stop order
    report.py     the live figures, the completion rule, the recording's check, launch.json
    start.py      spawning the processes and waiting for every token, within the deadline
    liveness.py   services that stop answering: reported, and past their hang limit restarted
    supervise.py  deaths and restarts, lost services, a stalled recorder, the run's end
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal, TextIO

from .. import transport
from .plan import DEFAULT_START_MODE, make_plan
from .supervise import Supervisor


class Runner(Supervisor):
    """Starts, watches and stops one run's processes.

    Every service line goes to DIR/<run>/launch.log prefixed with its process name, and is
    echoed to `log` (default stderr; None: the file only; a callable: called per line).
    Warnings (a service died, restarted, lost, frozen; the recorder stalled) go to
    launch.log, to `warnings`, and to `on_warning` if set.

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
                 anchors_per_process: int = 1, start_mode: str = DEFAULT_START_MODE,
                 start_timeout: float | None = None, supervise: bool = True,
                 check_port: bool = False, secure_options: dict | None = None) -> None:
        plan = make_plan(scenario, run_id=run_id, out=out, port=port, speed=speed,
                         epochs=epochs, estimator=estimator, deadline_ms=deadline_ms,
                         overrides=overrides, anchor_args=anchor_args,
                         recorder_args=recorder_args, own_router=own_router, secure=secure,
                         secure_mode=secure_mode, anchors_per_process=anchors_per_process,
                         start_mode=start_mode, start_timeout=start_timeout,
                         check_port=check_port, secure_options=secure_options)
        super().__init__(plan, log=log, log_level=log_level, grace_s=grace_s,
                         supervise=supervise)
