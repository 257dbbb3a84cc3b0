"""The recorder: every message of the run into a Rerun recording, the run's bookkeeping and
what summary.json says about the recording itself (segments, stalls, drops, missing epochs).

  * core.py: `RecorderCore`, testable without Zenoh (the inbox, the recording, the end);
  * summary.py: `RunSummary` (scored by scoring.py), `SegmentState`, the `recording` block;
  * storage.py: a full disk or a write error ends it in one line (`EXIT_STORAGE`);
  * limits.py: per-key rate limits in front of it;
  * rebuild.py: the same summary from the file alone (`toatrack summarize`);
  * __main__.py: the service (`toatrack recorder`).

A TOA sample that reaches the recorder after the estimate of its epoch did is counted late
(fusion had closed that epoch before it was sent); fusion's own late count, read from its
health queryable, is kept beside it under `fusion`.
"""

from __future__ import annotations

from .core import INBOX_SIZE, STALL_S, RecorderCore
from .storage import EXIT_STORAGE, StorageError, StorageGuard
from .summary import (
    RunSummary,
    SegmentState,
    build_summary,
    epoch_ranges,
    merge_counters,
    recording_block,
    write_png,
    write_summary,
)

__all__ = ["EXIT_STORAGE", "INBOX_SIZE", "STALL_S", "RecorderCore", "RunSummary",
           "SegmentState", "StorageError", "StorageGuard", "build_summary", "epoch_ranges",
           "merge_counters", "recording_block", "write_png", "write_summary"]
