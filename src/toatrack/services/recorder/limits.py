"""Per-key rate limits in front of the recorder: a flood on one key costs the run nothing.

Every data key of a run carries one message per epoch (an anchor's TOA of one emitter, a
truth, an estimate, a command). A participant with a legitimate certificate may still
flood its own keys (a faulty or compromised anchor: issue 15 measured 5,000 Toa/s): the
recorder would decode, keep and write every one, and the run would lose its CPU. A token
bucket per key lets `per_epoch` messages per epoch through, with a burst of `burst` (a
restarted fusion re-publishes up to a window of estimates at once, a restarted recorder
receives a publisher's cache per key); what exceeds it is dropped before it is decoded,
counted per key (summary.json `recording.rate_limited`) and under the reason
"rate-limited" of its kind.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from ... import messages

PER_EPOCH = 3.0  # messages per key and epoch let through (the normal rate is 1)
# a restarted recorder receives a publisher's whole cache per key at once (state.py's
# CACHE_DEPTH, four epoch windows) and live epochs meanwhile
BURST = 5 * messages.EPOCH_WINDOW
MAX_KEYS = 4096  # distinct keys tracked; further ones share one bucket
OVERFLOW = "(other keys)"


class KeyRates:
    """Token buckets per key: `rate` tokens a second, at most `burst` (thread-safe)."""

    def __init__(self, rate_hz: float, burst: float = BURST, max_keys: int = MAX_KEYS) -> None:
        self.rate = float(rate_hz)
        self.burst = float(burst)
        self.max_keys = int(max_keys)
        self._buckets: dict[str, list[float]] = {}  # key -> [tokens, last refill]
        self._lock = threading.Lock()
        self.dropped: dict[str, int] = {}

    @classmethod
    def per_epoch(cls, epoch_wall_s: float, per_epoch: float = PER_EPOCH,
                  burst: float = BURST) -> KeyRates | None:
        """Buckets for `per_epoch` messages per epoch of `epoch_wall_s` seconds; None (no
        limit) when per_epoch <= 0 or the epoch's wall time is unknown."""
        if per_epoch <= 0 or epoch_wall_s <= 0:
            return None
        return cls(per_epoch / epoch_wall_s, burst)

    @property
    def enabled(self) -> bool:
        return self.rate > 0

    def allow(self, key: str, now: float | None = None) -> bool:
        """Take a token from `key`'s bucket; False (and counted) when it is empty."""
        now = time.monotonic() if now is None else now
        with self._lock:
            b = self._buckets.get(key)
            if b is None:
                if len(self._buckets) >= self.max_keys:
                    key = OVERFLOW
                    b = self._buckets.get(key)
                if b is None:
                    b = self._buckets[key] = [self.burst, now]
            tokens = min(self.burst, b[0] + (now - b[1]) * self.rate)
            b[1] = now
            if tokens >= 1.0:
                b[0] = tokens - 1.0
                return True
            b[0] = tokens
            self.dropped[key] = self.dropped.get(key, 0) + 1
            return False

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.dropped)


class Handoff:
    """Takes samples off Zenoh's threads: the subscriber callback only queues the sample
    (a bounded queue, `on_full` told of each one that does not fit) and one thread decodes,
    validates and offers them (`cb`). A restarted recorder receives thousands of cached
    samples at once; decoded on Zenoh's receiving thread they kept it from reading its link
    for longer than the lease on a loaded host, and the router closed the session (the
    live epochs meanwhile lost: measured 16 of 150 at load 16)."""

    def __init__(self, cb: Callable[[Any], None], maxsize: int,
                 on_full: Callable[[Any], None], name: str = "recorder-decode") -> None:
        self.cb = cb
        self.on_full = on_full
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(maxsize)))
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def __call__(self, sample: Any) -> None:
        try:
            self._q.put_nowait(sample)
        except queue.Full:
            self.on_full(sample)

    def pending(self) -> int:
        return self._q.qsize()

    def _run(self) -> None:
        while True:
            sample = self._q.get()
            if sample is None:
                return
            try:
                self.cb(sample)
            except Exception:  # the callback counts its own failures; never stop here
                pass

    def close(self, timeout: float = 10.0) -> None:
        """Decode what is queued, then stop (after the subscribers are undeclared)."""
        while True:
            try:
                self._q.put(None, timeout=0.5)
                break
            except queue.Full:
                if not self._thread.is_alive():
                    return
        self._thread.join(timeout)
