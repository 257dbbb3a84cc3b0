"""`toatrack launch`, the local process runner (its user-facing description: `cli.py`).

Split by responsibility, one module each: `plan` (what runs), `start` (spawning, the
start-up deadline), `zygote` (the pre-forked interpreter the services fork from),
`watch` (the runner's Zenoh session), `supervise` (deaths, restarts, lost and frozen
services, the run's end), `stop` (the stop order), `report` (the completion rule, the
verdict, launch.json), `cli` (flags and `main`); `runner.Runner` puts them together."""

from __future__ import annotations

from .base import (
    EXIT_DISRUPTED,
    EXIT_INCOMPLETE,
    EXIT_OK,
    EXIT_RESTARTED,
    EXIT_USAGE,
    MAX_RESTARTS,
    MIN_ESTIMATED,
    RECORD,
    Child,
    LaunchError,
    default_run_id,
    exit_reason,
    port_in_use,
    port_listening,
    signal_name,
)
from .cli import build_parser, format_summary, main, recorder_view_args, unique_run_id
from .report import recover_recording
from .runner import Runner

__all__ = ["EXIT_DISRUPTED", "EXIT_INCOMPLETE", "EXIT_OK", "EXIT_RESTARTED", "EXIT_USAGE",
           "MAX_RESTARTS", "MIN_ESTIMATED", "RECORD", "Child", "LaunchError", "Runner",
           "build_parser", "default_run_id", "exit_reason", "format_summary", "main",
           "port_in_use", "port_listening", "recorder_view_args", "recover_recording",
           "signal_name", "unique_run_id"]
