"""The run's epoch clock: epoch j's wall time at a real-time factor, shared by the services
that pace themselves (target, anchors, mobiles)."""

from __future__ import annotations

import threading
import time


class EpochClock:
    """Maps epochs to wall time: epoch j at t0 + j * dT / speed (speed = real-time factor)."""

    def __init__(self, epoch_interval: float, speed: float = 1.0, t0: float | None = None):
        if speed <= 0:
            raise ValueError("speed must be > 0")
        self.dt = float(epoch_interval)
        self.speed = float(speed)
        self.t0 = time.time() if t0 is None else float(t0)

    @property
    def wall_interval(self) -> float:
        return self.dt / self.speed

    def sim_time(self, epoch: int) -> float:
        return epoch * self.dt

    def wall_time(self, epoch: int) -> float:
        return self.t0 + epoch * self.wall_interval

    def sleep_until(self, epoch: int, stop: threading.Event) -> bool:
        """Sleep until epoch's wall time; False if `stop` was set meanwhile."""
        while not stop.is_set():
            left = self.wall_time(epoch) - time.time()
            if left <= 0:
                return True
            stop.wait(min(left, 0.5))  # a stop wakes it; the cap only bounds a missed one
        return False


# --------------------------------------------------------------------------- service
