"""The live viewer's address: its default port, its gRPC URL, a URL flag checked up front.
Light on purpose (no Rerun import): service and CLI parsers use it."""

from __future__ import annotations

import argparse

DEFAULT_VIEWER_PORT = 9876  # rerun's own default: `--view` reuses a viewer already there


def viewer_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{int(port)}/proxy"


def viewer_url_arg(text: str) -> str:
    """A viewer's gRPC URL, checked up front (Rerun's own rule)."""
    if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")) or \
            not text.rstrip("/").endswith("/proxy"):
        raise argparse.ArgumentTypeError(
            f"not a viewer URL: {text!r} (rerun+http://HOST:PORT/proxy)")
    return text


def spawn_viewer(port: int = DEFAULT_VIEWER_PORT, headless: bool = False) -> tuple[int | None, str]:
    """Start the pinned viewer (this environment's `rerun`) listening on 127.0.0.1:port,
    unless one already listens there; (its pid or None, its gRPC URL). Detached: it stays
    open after the run. Rerun's own spawn, with the bind address kept to loopback."""
    import rerun_bindings

    from .files import rerun_executable

    pid = rerun_bindings.spawn(
        port=int(port), executable_path=rerun_executable(), hide_welcome_screen=True,
        detach_process=not headless, headless=headless,
        extra_args=["--bind", "127.0.0.1"], extra_env=[("RERUN_APP_ONLY", "true")],
    )
    return pid, viewer_url(port)
