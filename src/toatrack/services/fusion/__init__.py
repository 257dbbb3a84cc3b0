"""Fusion: assembles each epoch's TOA samples and runs the estimator.

The parts, each testable without Zenoh but the last:

* `assembler.py`: `EpochAssembler`, the timing decisions (complete, deadline, empty, late,
  ahead of the clock, gaps to fill from the run's store);
* `clock.py`: `FusionClock`, the run's present epoch from a quorum of anchors and fusion's
  own clock (no single message moves it);
* `core.py`: `FusionCore`, the estimator with the mobiles' commands, resuming a
  predecessor's track (`TrackState`, estimators/base.py) and gating the statuses after it;
* `gate.py`: `RestartGate`, the check against prior-free fixes;
* `track.py`: the track state on the wire;
* `node.py`: `FusionNode`, the Zenoh side (subscriptions, liveliness, publishers, the
  loop, the store), under `__main__.py`'s thin shell.
"""

from __future__ import annotations

from .assembler import ClosedEpoch, EpochAssembler, InputAssembler, sample_order
from .clock import FusionClock
from .core import ABSENT_EPOCHS, FusionCore, mark_partial, state_of_estimate
from .gate import (
    COLD_CONSISTENT_EPOCHS,
    GATE_RATIO,
    GATE_SIGMA_FLOOR_M,
    REINIT_EPOCHS,
    RESTART_CONSISTENT_EPOCHS,
    RESUMED_EPOCHS,
    RestartGate,
    prior_free_fixes,
)

__all__ = ["ABSENT_EPOCHS", "COLD_CONSISTENT_EPOCHS", "GATE_RATIO", "GATE_SIGMA_FLOOR_M",
           "REINIT_EPOCHS", "RESTART_CONSISTENT_EPOCHS", "RESUMED_EPOCHS", "ClosedEpoch",
           "EpochAssembler", "FusionClock", "FusionCore", "InputAssembler", "RestartGate",
           "mark_partial", "prior_free_fixes", "sample_order", "state_of_estimate"]
