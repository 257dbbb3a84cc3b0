"""What a restarted recorder needs of its predecessors: their segments completed if a
killed writer left them without a footer, how far back to ask the publishers' caches,
and the identity by which a message an earlier segment holds is recognised when the
caches send it again."""

from __future__ import annotations

import os
import time
from pathlib import Path

from ... import messages
from .summary import SegmentState


def pid_alive(pid: int) -> bool:
    if not pid or pid == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def repair_earlier(previous: list[SegmentState]) -> list[dict]:
    """Complete the earlier segments a killed recorder left without a footer (or cut
    short), unless their writer may still be alive (its pid runs: then they are only
    read, through a repaired copy)."""
    from ...recording import repair

    out: list[dict] = []
    for st in previous:
        if st.stop is not None or pid_alive(st.pid):
            continue
        try:
            out += repair([st.path], timeout_s=30.0)["segments"]
        except Exception as exc:  # never a reason not to record
            out.append({"path": st.path, "repaired": False, "error": str(exc)[:200]})
    return out


def history_age(first: Path, index: int, margin_s: float = 3.0) -> float | None:
    """How far back the recorder of segment `index` asks the publishers' caches: since
    its predecessor last wrote (its segment's mtime) and a margin; None (all they keep)
    for the first one (started late, by hand, say)."""
    if index == 0:
        return None
    from ...recording.files import segment_path

    try:
        last = segment_path(first, index - 1).stat().st_mtime
    except OSError:
        return None
    return max(0.0, time.time() - last) + margin_s


def message_identity(msg: messages.Message) -> tuple | None:
    """What makes a message the same one again (None: never recognised)."""
    if isinstance(msg, messages.Toa):
        return (msg.receiver, msg.emitter, msg.epoch)
    if isinstance(msg, messages.Emission):
        return (msg.emitter, msg.epoch)
    if isinstance(msg, messages.EstimateMsg):
        return (msg.epoch, msg.sent)
    if isinstance(msg, messages.CommandMsg):
        return (msg.mobile, msg.epoch)
    return None
