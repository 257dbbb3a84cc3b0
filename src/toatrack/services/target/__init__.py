"""The target: the run's epoch clock and the emitter (design.md §1).

Epoch j happens at T_j = j dT (sim time), on the wall at t0 + T_j / speed; the target is
at Trajectory(T_j) and emits at MeasurementModel.emission_time(j, target, T_j), exactly
as in the offline simulator."""

from __future__ import annotations

import time

from ... import messages
from ...measurement import MeasurementModel
from ...model import TARGET_ID
from ...scenario import Scenario
from ...world import World


class TargetEmitter:
    """Truth of the target's emission at each epoch (no I/O)."""

    def __init__(self, sc: Scenario, run: str, seed: int | None = None):
        self.sc = sc
        self.run = run
        self.world = World(sc)
        self.model = MeasurementModel.from_scenario(sc, seed=seed)

    def emission(self, epoch: int) -> messages.Emission:
        t = self.world.epoch_time(epoch)
        y, vy = self.world.target_state(epoch)
        return messages.Emission(run=self.run, epoch=epoch, emitter=TARGET_ID,
                                 t_emit=self.model.emission_time(epoch, TARGET_ID, t),
                                 position=[float(v) for v in y],
                                 velocity=[float(v) for v in vy], sent=time.time())
