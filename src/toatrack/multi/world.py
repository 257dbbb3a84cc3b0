"""The truth of a multi-target run: every target's path and schedule, and the mobiles.

Target k of `[[targets]]` has the id "target/k"; it exists from `first_epoch` to
`last_epoch` (the GOSPA truth set) and emits every `period / epoch_interval` epochs from
`first_epoch`. A scenario with one `[target]` is one tagged target emitting every epoch, at
the very positions `world.World` gives (the same `Trajectory`), so the single-target
simulator and this one see the same truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scenario import Scenario, TargetEntry
from ..trajectories import Trajectory
from ..world import World

ANONYMOUS = "target/*"  # the emitter written on a TOA that carries no id (and on a false one)


def target_id(k: int) -> str:
    return f"target/{k}"


@dataclass(frozen=True)
class TargetTruth:
    """One target: its id, path, and when it exists and emits."""

    id: str
    entry: TargetEntry
    trajectory: Trajectory
    every: int  # emits every `every` epochs
    last_epoch: int  # inclusive

    @property
    def tagged(self) -> bool:
        return self.entry.tagged

    def alive(self, epoch: int) -> bool:
        return self.entry.first_epoch <= epoch <= self.last_epoch

    def emits(self, epoch: int) -> bool:
        return self.alive(epoch) and (epoch - self.entry.first_epoch) % self.every == 0


class MultiWorld(World):
    """`World` (mobiles, clock) with every target of the scenario."""

    def __init__(self, sc: Scenario):
        super().__init__(sc)
        self.targets: list[TargetTruth] = []
        for k, e in enumerate(sc.targets):
            every = 1 if e.period is None else max(1, round(e.period / sc.epoch_interval))
            last = sc.epochs - 1 if e.last_epoch is None else e.last_epoch
            traj = self.trajectory if k == 0 else Trajectory(e.path)
            self.targets.append(TargetTruth(target_id(k), e, traj, every, last))

    def target_states(self, epoch: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """(position, velocity) of every target alive at `epoch` (the truth set)."""
        t = self.epoch_time(epoch)
        return {tt.id: tt.trajectory.state(t) for tt in self.targets if tt.alive(epoch)}

    def emitting(self, epoch: int) -> list[str]:
        return [tt.id for tt in self.targets if tt.emits(epoch)]

    def emitters(self, epoch: int) -> dict[str, np.ndarray]:
        """True positions of everything that emits at `epoch`: targets first, then mobiles
        (the order `MeasurementModel.epoch_data` draws in)."""
        t = self.epoch_time(epoch)
        out = {tt.id: tt.trajectory.state(t)[0] for tt in self.targets if tt.emits(epoch)}
        out.update({k: v.position.copy() for k, v in self.vehicles.items()})
        return out

    def tagged(self) -> dict[str, bool]:
        return {tt.id: tt.tagged for tt in self.targets}
