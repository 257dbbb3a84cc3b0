"""The rate limits of the `events` log: a persisting condition writes one line per
`every` epochs, and the next line counts the ones not shown."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .. import model


class RateLimit:
    """At most one line per `every` epochs per key; the next line counts the ones not shown."""

    def __init__(self, every: int) -> None:
        self.every = max(1, int(every))
        self._state: dict[str, list[int]] = {}  # key -> [epoch of the last line, suppressed]

    def allow(self, key: str, epoch: int) -> tuple[bool, int]:
        st = self._state.get(key)
        if st is None or epoch - st[0] >= self.every:
            hidden = st[1] if st is not None else 0
            self._state[key] = [epoch, 0]
            return True, hidden
        st[1] += 1
        return False, 0


class StatusEvents:
    """The events line of an estimate's status: on every change; while it stays degraded
    or predicted, one line per `every` epochs with the count of the similar ones."""

    def __init__(self, every: int) -> None:
        self.every = max(1, int(every))
        self._last = "ok"
        self._logged_epoch: int | None = None
        self._suppressed = 0

    def line(self, epoch: int, estimate: model.Estimate) -> tuple[str, str] | None:
        """(text, level) to log for this estimate, or None."""
        status = estimate.status
        changed = status != self._last
        self._last = status
        if status == "ok":
            return (f"epoch {epoch}: status back to ok", "INFO") if changed else None
        if not (changed or self._logged_epoch is None
                or epoch - self._logged_epoch >= self.every):
            self._suppressed += 1
            return None
        miss = f"; missing {', '.join(estimate.missing)}" if estimate.missing else ""
        why = f"; {estimate.detail}" if estimate.detail else ""
        more = (f" (+{self._suppressed} similar epochs not shown)"
                if self._suppressed and not changed else "")
        self._logged_epoch = epoch
        self._suppressed = 0
        return (f"epoch {epoch}: estimate {status} ({estimate.n_toa} TOAs{miss}{why}){more}",
                "WARN")
