"""The navigator: one velocity command per mobile sensor for each estimate (the scenario's
navigation.law: cubic or intercept). It never reads truth; it runs the very navigator the
offline simulator runs.

Coasting: when the estimate of the next epoch is overdue (fusion killed, frozen or
catching up), the navigator commands on a prediction instead of leaving every mobile on
its last velocity: the last real estimate's target moved at its velocity, each mobile
moved by the commands issued since (what the vehicle does with them), the target's
covariance grown by the navigation spec's expected acceleration. It coasts for at most
navigation.coast_s. A real estimate is the base of every later prediction, but an epoch
is commanded once: a late real estimate of an epoch already coasted, or fusion's catch-up
after a restart, commands nothing. A second command for one epoch races the vehicle's
move, and fusion, which takes the commands as the mobiles' known input, could then hold
another one than the vehicle executed (measured: 28-29 degraded epochs to the end of the
run after a 3 s fusion freeze, when each catch-up estimate re-commanded the present).

"Overdue" needs the run's clock, which the navigator learns from the estimates' arrival
times (arrival - epoch x wall interval, the run's start plus fusion's latency): the lower
quartile of the last 32, so that neither one early message (an epoch far ahead) nor a
burst of late ones (a catch-up) moves it."""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from ... import messages, model
from ...navigation import navigator_for_scenario
from ...scenario import Scenario

# wall intervals after its usual arrival that an estimate is overdue. The vehicle moves on
# at ~1.0 (the next emission), and a coasted command must be there well before: a command
# that crosses the move in flight is one fusion (by the stamps) thinks in time and the
# vehicle never applied. 0.7 left ~30 ms at 5x and lost the mobile's track in 2 of 3 runs
# after a 3 s fusion freeze; an estimate later than this is not lost, only not commanded
GRACE = 0.35
OFFSETS = 32  # arrival offsets the clock keeps
MIN_OFFSETS = 3  # arrivals seen before the clock is trusted (coasting starts)


class NavigatorCore:
    """Estimate message -> command messages, in epoch order (older estimates ignored);
    coast(now) -> commands for an overdue epoch (see the module docstring)."""

    def __init__(self, sc: Scenario, run: str, wall_interval: float | None = None):
        self.run = run
        self.nav = navigator_for_scenario(sc)
        self.dt = float(sc.epoch_interval)
        self.wall = self.dt if wall_interval is None else float(wall_interval)
        self.coast_epochs = int(sc.navigation.coast_s / self.dt + 1e-9)
        self.accel = float(sc.navigation.intercept_accel)
        self.last_epoch = -1  # the latest epoch commanded (real or coasted)
        self.last_real: messages.EstimateMsg | None = None
        self.window = messages.EPOCH_WINDOW
        self.start_epoch = 0  # the window's reference before any estimate (run_epoch)
        self.coasted = 0  # epochs commanded on a prediction
        self._issued: dict[int, dict[str, np.ndarray]] = {}  # epoch -> mobile -> velocity
        self._offsets: collections.deque[float] = collections.deque(maxlen=OFFSETS)

    @property
    def last_real_epoch(self) -> int:
        return -1 if self.last_real is None else self.last_real.epoch

    def check_epoch(self, epoch: int) -> None:
        """Raise InvalidMessage("epoch-out-of-window") for an estimate too far ahead: taken,
        it would make every real estimate after it look old."""
        err = messages.out_of_window(epoch, max(self.last_epoch + 1, self.start_epoch),
                                     self.window)
        if err is not None:
            raise err

    def commands(self, msg: messages.EstimateMsg,
                 now: float | None = None) -> list[messages.CommandMsg]:
        """The commands of a real estimate: none for one older than the last real one, and
        none for an epoch already commanded (coasted), whose estimate only becomes the
        base of the predictions to come."""
        if msg.epoch <= self.last_real_epoch:
            return []
        self.check_epoch(msg.epoch)
        self._offsets.append((time.time() if now is None else now) - msg.epoch * self.wall)
        self.last_real = msg
        for e in [e for e in self._issued if e < msg.epoch]:
            del self._issued[e]
        if msg.epoch <= self.last_epoch:
            return []
        self.last_epoch = msg.epoch
        return self._command(msg.to_estimate())

    def overdue(self, now: float) -> int | None:
        """The epoch to coast at wall time `now`, None if none is (yet) or may be."""
        if self.last_real is None or len(self._offsets) < MIN_OFFSETS:
            return None
        e = self.last_epoch + 1
        if e - self.last_real_epoch > self.coast_epochs:
            return None
        t0 = float(np.quantile(np.asarray(self._offsets), 0.25))
        return e if now >= t0 + (e + GRACE) * self.wall else None

    def coast(self, now: float | None = None) -> list[messages.CommandMsg]:
        """Commands for the overdue epoch on the prediction ([] if none is overdue)."""
        e = self.overdue(time.time() if now is None else now)
        if e is None:
            return []
        self.last_epoch = e
        self.coasted += 1
        return self._command(self._predicted(e))

    def _predicted(self, epoch: int) -> model.Estimate:
        """The last real estimate carried to `epoch`: the target at constant velocity, each
        mobile by the commands issued since (held where none was)."""
        assert self.last_real is not None
        est = self.last_real.to_estimate()
        lag = epoch - est.epoch
        t = lag * self.dt
        v = np.asarray(est.velocity, dtype=float)
        y = np.asarray(est.position, dtype=float) + (t * v if np.all(np.isfinite(v)) else 0.0)
        cov = est.position_cov
        if cov is not None:
            cov = np.asarray(cov, dtype=float) + (0.5 * self.accel * t * t) ** 2 * np.eye(len(y))
        mobiles = {}
        for k, z in est.mobiles.items():
            z = np.asarray(z, dtype=float).copy()
            u = None
            for j in range(est.epoch, epoch):
                u = self._issued.get(j, {}).get(k, u)
                if u is not None:
                    z = z + self.dt * u
            mobiles[k] = z
        return dataclasses.replace(est, epoch=epoch, position=y, mobiles=mobiles,
                                   position_cov=cov, status="predicted",
                                   detail=f"navigator: coasted {lag} epochs")

    def _command(self, est: model.Estimate) -> list[messages.CommandMsg]:
        cmds = self.nav.commands(est)
        self._issued[int(est.epoch)] = {k: np.asarray(c.velocity, dtype=float)
                                        for k, c in cmds.items()}
        return [messages.CommandMsg.from_command(self.run, int(est.epoch), c)
                for c in cmds.values()]
