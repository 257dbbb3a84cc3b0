"""A mobile sensor: a vehicle that applies the navigator's velocity commands, emits its
own signal and measures the target's (phi, eq. 3).

Kinematics match the offline simulator exactly: z_0 = start and, when the target's epoch j
emission arrives, z_j = z_{j-1} + dT cap(u_{j-1}) with u_{j-1} the command issued for epoch
j-1's estimate; a command that is late is not waited for, the last one is held. Its phi
Toa says which command it moved with (`applied`), so fusion need not guess from stamps.

Restarted mid-run, the vehicle is where it stood when its controller died, not at its
start: `resume` takes its last emission (kept by the run's store, services/state.py). A
vehicle whose controller is down stands still (the usual command-timeout watchdog), so
the first emission after the restart is at that position and the held velocity is zero
until a new command comes."""

from __future__ import annotations

import threading
import time

import numpy as np

from ... import messages
from ...measurement import MeasurementModel
from ...model import TARGET_ID, mobile_id
from ...scenario import Scenario
from ...world import MobileVehicle


class MobileNode:
    """Vehicle + emitter + phi receiver for one mobile sensor (no I/O)."""

    def __init__(self, sc: Scenario, index: int, run: str, seed: int | None = None):
        if not 0 <= index < len(sc.mobiles):
            raise ValueError(f"mobile index {index} not in 0..{len(sc.mobiles) - 1}")
        spec = sc.mobiles[index]
        self.id = mobile_id(index)
        self.run = run
        self.dt = sc.epoch_interval
        self.vehicle = MobileVehicle(spec.start, spec.max_speed)
        self.model = MeasurementModel.from_scenario(sc, seed=seed)
        self.epoch = -1  # the epoch whose position the vehicle holds
        self.commands: dict[int, np.ndarray] = {}
        self.held = 0  # epochs moved on a held (late or missing) command
        self.applied = -1  # the epoch of the command whose velocity it holds (-1: none)
        self.window = messages.EPOCH_WINDOW
        self.resumed_from: int | None = None  # epoch of the emission resumed from
        self._standing = False  # resumed: the next emission is where it stood
        self._lock = threading.Lock()

    def resume(self, em: messages.Emission) -> None:
        """Continue from this sensor's own last emission (a restart mid-run)."""
        if em.emitter != self.id:
            raise ValueError(f"{em.emitter}'s emission is not {self.id}'s")
        with self._lock:
            self.vehicle.position = np.asarray(em.position, dtype=float).copy()
            self.vehicle.velocity = np.zeros_like(self.vehicle.position)
            self.applied = -1
            self.epoch = int(em.epoch)
            self.resumed_from = int(em.epoch)
            self._standing = True
            self.commands = {e: c for e, c in self.commands.items() if e >= self.epoch}

    def check_epoch(self, epoch: int) -> None:
        """Raise InvalidMessage("epoch-out-of-window") for an epoch too far ahead of the next
        one expected: a spoofed truth epoch must not make the vehicle advance (loop) that
        far, nor a command sit in the table forever."""
        err = messages.out_of_window(epoch, self.epoch + 1, self.window)
        if err is not None:
            raise err

    def on_command(self, cmd: messages.CommandMsg) -> None:
        self.check_epoch(cmd.epoch)
        with self._lock:
            if cmd.epoch >= self.epoch:  # a command for an epoch already moved past is useless
                self.commands[cmd.epoch] = np.asarray(cmd.velocity, dtype=float)

    def on_target(self, em: messages.Emission) -> tuple[messages.Emission, messages.Toa] | None:
        """The target emitted epoch j: move to z_j, emit, measure phi. None if stale; raises
        InvalidMessage if j is too far ahead (check_epoch)."""
        j = em.epoch
        with self._lock:
            if j <= self.epoch:
                return None
            self.check_epoch(j)
            if self.epoch < 0:
                self.epoch = 0  # z_0 = start; later epochs move from here
            if self._standing:  # it stood still while its controller was down
                self._standing = False
                self.epoch = j
            while self.epoch < j:
                cmd = self.commands.pop(self.epoch, None)
                if cmd is None:
                    self.held += 1
                else:
                    self.applied = self.epoch
                self.vehicle.advance(cmd, self.dt)
                self.epoch += 1
            for e in [e for e in self.commands if e < self.epoch]:
                del self.commands[e]
            z = self.vehicle.position.copy()
            vel = self.vehicle.velocity.copy()
            applied = self.applied
        t = j * self.dt
        own = messages.Emission(run=self.run, epoch=j, emitter=self.id,
                                t_emit=self.model.emission_time(j, self.id, t),
                                position=[float(v) for v in z],
                                velocity=[float(v) for v in vel], sent=time.time())
        phi = self.model.toa(j, self.id, TARGET_ID, z, np.asarray(em.position), em.t_emit)
        toa = messages.Toa(run=self.run, epoch=j, receiver=self.id, emitter=TARGET_ID,
                           toa=phi, receiver_position=None, sent=time.time(),
                           applied=applied)
        return own, toa
