"""Close a recording on SIGTERM / SIGINT, so the file is complete (its footer written)."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterable
from types import FrameType
from typing import Any, Protocol


class Closable(Protocol):
    """What is closed on a signal: a writer.RunRecording (not imported: the writer imports
    this module)."""

    def close(self, stop: dict | None = None) -> None: ...


def install_close_on_signal(
    rec: Closable,
    signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT),
) -> Callable[[], None]:
    """On SIGTERM/SIGINT close `rec` (so the file is complete), then behave as before: call the
    previous Python handler if there was one (SIGINT's default raises KeyboardInterrupt), else
    raise SystemExit(128 + signum) so `finally` blocks (e.g. closing a Zenoh session) run.

    Must be called from the main thread. Returns a function that restores the old handlers.
    """
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: FrameType | None) -> None:
        rec.close(stop={"reason": "signal", "signal": int(signum)})
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif prev == signal.SIG_IGN:
            return
        else:
            raise SystemExit(128 + signum)

    for s in signals:
        previous[s] = signal.getsignal(s)
        signal.signal(s, handler)

    def restore() -> None:
        for s, prev in previous.items():
            signal.signal(s, prev if prev is not None else signal.SIG_DFL)

    return restore
