"""The track state on the wire: an estimator's `TrackState` as fusion publishes it each
epoch on `toatrack/<run>/state/fusion/<target>` (messages.TrackStateMsg), and back."""

from __future__ import annotations

import time

import msgspec

from ... import messages
from ...estimators.base import TrackState

_FIELDS = TrackState.__struct_fields__


def state_message(run: str, state: TrackState, sent: float | None = None
                  ) -> messages.TrackStateMsg:
    """The wire message of `state` (its epoch must be one the estimator stepped: >= 0)."""
    return messages.TrackStateMsg(run=run, sent=time.time() if sent is None else sent,
                                  **msgspec.structs.asdict(state))


def state_from_message(msg: messages.Message) -> TrackState:
    """The TrackState a (validated) TrackStateMsg carries; ValueError for another kind."""
    if not isinstance(msg, messages.TrackStateMsg):
        raise ValueError(f"not a track state: {msg.kind}")
    return TrackState(**{f: getattr(msg, f) for f in _FIELDS})
