"""The simulated world: where the target and the mobile sensors truly are each epoch.

Epoch j happens at T_j = j * dT. The target is at Trajectory(T_j). A mobile sensor
starts at its deployment position and, between epochs j-1 and j, moves with the
velocity commanded after epoch j-1's estimate (speed capped at its top speed):

    z_0 = start,   z_j = z_{j-1} + dT * cap(u_{j-1}).

The offline simulator and the target/mobile services use these same objects, which is
what lets the distributed run reproduce the offline run exactly.
"""

from __future__ import annotations

import numpy as np

from .model import TARGET_ID, mobile_id
from .scenario import Scenario
from .trajectories import Trajectory


def cap_speed(velocity: np.ndarray, max_speed: float) -> np.ndarray:
    """Scale `velocity` down to `max_speed` if it is faster; direction kept."""
    v = np.asarray(velocity, dtype=float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"velocity must be finite, got {v}")
    speed = float(np.linalg.norm(v))
    if speed > max_speed > 0.0:
        return v * (max_speed / speed)
    return v.copy()


class MobileVehicle:
    """A mobile sensor's kinematics: integrates speed-capped velocity commands."""

    def __init__(self, start: np.ndarray, max_speed: float):
        self.position = np.array(start, dtype=float)
        self.velocity = np.zeros_like(self.position)
        self.max_speed = float(max_speed)

    def advance(self, command: np.ndarray | None, dt: float) -> np.ndarray:
        """Move for dt under `command` (None: hold the last velocity); returns position."""
        if command is not None:
            self.velocity = cap_speed(command, self.max_speed)
        self.position = self.position + dt * self.velocity
        return self.position.copy()


class World:
    """Truth for one run: the target's path and every mobile vehicle."""

    def __init__(self, sc: Scenario):
        self.scenario = sc
        self.trajectory = Trajectory(sc.target)
        self.vehicles = {mobile_id(k): MobileVehicle(m.start, m.max_speed)
                         for k, m in enumerate(sc.mobiles)}

    def epoch_time(self, epoch: int) -> float:
        return epoch * self.scenario.epoch_interval

    def target_state(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        return self.trajectory.state(self.epoch_time(epoch))

    def emitters(self, epoch: int) -> dict[str, np.ndarray]:
        """True positions of everything that emits at this epoch."""
        out = {TARGET_ID: self.target_state(epoch)[0]}
        out.update({k: v.position.copy() for k, v in self.vehicles.items()})
        return out

    def advance_mobiles(self, commands: dict[str, np.ndarray]) -> None:
        """Apply the commands issued after this epoch's estimate (move to the next epoch)."""
        dt = self.scenario.epoch_interval
        for k, vehicle in self.vehicles.items():
            vehicle.advance(commands.get(k), dt)
