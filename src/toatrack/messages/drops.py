"""Counting what is received and dropped: `DropCounter`, one per service, counts
messages per kind (received, late, malformed by reason) for health replies and the run's
summary, and logs the first of each (kind, reason) so a flood of garbage cannot flood the
logs. Apart from the codec because it is the services' bookkeeping, not the wire's.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

from .fields import InvalidMessage

log = logging.getLogger("toatrack.messages")  # the name the package has always logged as


@dataclass
class DropCounter:
    """Counts messages per kind (received, late, malformed by reason); logs each
    (kind, reason) once, with the key it came on, so garbage never floods the log."""

    service: str = ""
    logger: logging.Logger = field(default=log)
    received: dict[str, int] = field(default_factory=dict)
    late: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, dict[str, int]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _logged: set = field(default_factory=set, repr=False)

    def ok(self, kind: str) -> None:
        with self._lock:
            self.received[kind] = self.received.get(kind, 0) + 1

    def count_late(self, kind: str, n: int = 1) -> None:
        with self._lock:
            self.late[kind] = self.late.get(kind, 0) + n

    def drop(self, kind: str, err: InvalidMessage, key: str = "") -> bool:
        """Count a dropped message; True the first time this (kind, reason) is seen."""
        with self._lock:
            per = self.malformed.setdefault(kind, {})
            per[err.reason] = per.get(err.reason, 0) + 1
            first = (kind, err.reason) not in self._logged
            self._logged.add((kind, err.reason))
        if first:
            self.logger.warning("%sdropped %s message on %s: %s (logged once per reason)",
                                f"{self.service}: " if self.service else "", kind, key, err)
        return first

    def error(self, kind: str, reason: str, exc: BaseException, key: str = "") -> bool:
        """Count a message that could not be handled (`reason` e.g. "handler-error",
        "record-error") as dropped; log it with its traceback once per (kind, exception
        type). True the first time."""
        with self._lock:
            per = self.malformed.setdefault(kind, {})
            per[reason] = per.get(reason, 0) + 1
            tag = (kind, reason, type(exc).__name__)
            first = tag not in self._logged
            self._logged.add(tag)
        if first:
            self.logger.error("%s%s: %s message on %s dropped: %r (logged once per kind and "
                              "exception type)", f"{self.service}: " if self.service else "",
                              reason, kind, key, exc, exc_info=exc)
        return first

    def malformed_total(self, kind: str) -> int:
        with self._lock:
            return sum(self.malformed.get(kind, {}).values())

    def snapshot(self) -> dict:
        """{kind: {received, late, malformed, reasons}} for health replies and summaries."""
        with self._lock:
            kinds = sorted(set(self.received) | set(self.late) | set(self.malformed))
            return {k: {"received": self.received.get(k, 0), "late": self.late.get(k, 0),
                        "malformed": sum(self.malformed.get(k, {}).values()),
                        "reasons": dict(self.malformed.get(k, {}))} for k in kinds}
