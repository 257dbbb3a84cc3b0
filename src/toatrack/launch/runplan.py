"""What a run is made of, decided before any process starts (plan.make_plan fills it; the
runner's RunState, in base.py, is built from it): a module of its own, so that base and plan
both import it and not each other."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from ..scenario import Scenario
    from ..services import topology


@dataclass
class RunPlan:
    """What a run is made of, decided before any process starts."""

    t_created: float
    scenario_arg: str
    overrides: list[str]
    sc: Scenario
    run_id: str
    out: Path
    run_dir: Path
    port: int
    router: str
    secure_mode: str | None
    speed: float
    epochs: int
    estimator: str
    start_mode: str
    table: list[topology.Node]
    procs: list[topology.Process]
    argv: dict[str, list[str]]  # process name -> its flags
    anchors_per_process: int
    start_timeout: float
    secure_dir: Path | None
    secure_s: float  # time spent making the key material
    log_file: TextIO  # launch.log, open
