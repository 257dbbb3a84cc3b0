"""`FusionCore`: runs the estimator on closed epochs with the commands the mobiles executed,
resumes a predecessor's track, and keeps the statuses honest after a restart.

Restarted mid-run, fusion resumes the estimator from the newest `TrackState` the run's
store kept (estimators/base.py: exactly where the estimator is deterministic), takes the
commands and estimates the epochs it missed, in order, from the samples the store kept;
the track goes on as if nothing had happened. Without a state it falls back to the last
estimate (the generic part of a state) or starts cold. `RestartGate` keeps estimates
"degraded" until the track agrees with prior-free TDOA fixes, and re-initialises an emitter
that keeps disagreeing; a mobile heard again after a silence is re-acquired the same way.
Re-initialising goes through the estimator contract too (`export_state` / `resume`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable

import msgspec
import numpy as np

from ... import messages
from ...estimators import Estimator
from ...estimators.base import TrackState, mat, vec
from ...model import STATUS_DEGRADED, STATUS_OK, STATUS_PREDICTED, EpochData, Estimate
from ...scenario import Scenario
from .assembler import ClosedEpoch
from .gate import (
    COLD_CONSISTENT_EPOCHS,
    GATE_RATIO,
    RESTART_CONSISTENT_EPOCHS,
    RESUMED_EPOCHS,
    RestartGate,
    fix_sigma,
    prior_free_fixes,
)

ABSENT_EPOCHS = 2  # a mobile silent for more epochs than this is re-acquired when heard
COMMAND_MEMORY = 50  # epochs of commands kept per mobile


def state_of_estimate(msg: messages.EstimateMsg) -> TrackState:
    """The generic part of a track state from a published estimate (no joint covariance):
    the fallback when the store kept no state."""
    cov = msg.mobiles_cov if msg.mobiles_cov is not msgspec.UNSET else {}
    return TrackState(epoch=msg.epoch, target=msg.target, position=list(msg.position),
                      velocity=list(msg.velocity),
                      mobiles={k: list(v) for k, v in msg.mobiles.items()},
                      mobiles_cov={k: [list(r) for r in c] for k, c in cov.items()})


class FusionCore:
    """Runs the estimator on closed epochs with the commands the mobiles executed.

    Commands arrive on a Zenoh thread (`on_command`) while the main thread estimates:
    the command table has its own lock, and `controls` returns a snapshot."""

    def __init__(self, estimator: Estimator, epoch_interval: float, mobiles: list[str],
                 max_speeds: dict[str, float] | None = None, signal_speed: float = 1.0,
                 dim: int = 2, seed: int | None = None):
        self.estimator = estimator
        self.seed = seed  # what the estimator was reset with (a re-initialisation resets it)
        self.signal_speed = float(signal_speed)
        self.dim = int(dim)
        self.dt = float(epoch_interval)
        self.mobiles = list(mobiles)
        self.max_speeds = dict(max_speeds or {})
        self.commands: dict[str, dict[int, np.ndarray]] = {m: {} for m in self.mobiles}
        # the senders' stamps: each command's, and when each mobile moved to each epoch
        # (its phi sample's), to tell which command it executed (controls)
        self._cmd_sent: dict[str, dict[int, float]] = {m: {} for m in self.mobiles}
        self._moved_at: dict[str, dict[int, float]] = {m: {} for m in self.mobiles}
        # what each mobile said it moved with to each epoch (Toa.applied; -1: stood still)
        self._applied: dict[str, dict[int, int]] = {m: {} for m in self.mobiles}
        self.late_commands = 0  # commands sent after their mobile had moved on
        self._lock = threading.Lock()
        self._prev: Estimate | None = None
        self._heard: dict[str, tuple[int, np.ndarray]] = {}  # mobile -> (epoch, track)
        self.reacquired: list[tuple[int, str, str]] = []  # (epoch, mobile, how)
        self.gate: RestartGate | None = None
        self.inherited = 0  # epochs its predecessors estimated (a restart: see resume)
        self.resumed_from: int | None = None  # the epoch of the state it resumed
        self.disrupted: dict[str, int] = {}  # epochs not "ok" for fusion's reasons, by why
        self.recovered = 0  # epochs estimated from samples the run's store kept

    # ------------------------------------------------------------ commands

    def on_command(self, mobile: str, epoch: int, velocity: Iterable[float],
                   sent: float | None = None) -> None:
        """A command for `epoch` (applied by the vehicle over [epoch, epoch + 1] if it came
        before the vehicle moved on); `sent`: its sender's stamp."""
        v = np.asarray(velocity, dtype=float)
        with self._lock:
            if mobile in self.commands:
                self.commands[mobile][epoch] = v
                if sent:  # 0: not stamped
                    self._cmd_sent[mobile][epoch] = float(sent)

    def on_moved(self, mobile: str, epoch: int, sent: float, applied: int | None = None
                 ) -> None:
        """Mobile `mobile` reported its phi sample of `epoch`, stamped `sent`: it had moved
        to its epoch-`epoch` position by then, with the command for epoch `applied` (-1:
        none; None: not said)."""
        with self._lock:
            if mobile in self._moved_at and sent:
                self._moved_at[mobile].setdefault(epoch, float(sent))
            if mobile in self._applied and applied is not None:
                self._applied[mobile].setdefault(epoch, int(applied))

    def in_time(self, mobile: str, epoch: int) -> bool:
        """Was the command for `epoch` sent before the vehicle moved on to epoch + 1? By
        the senders' stamps, not by the order fusion heard them (a frozen or restarted
        fusion hears everything at once); unknown stamps: yes."""
        sent = self._cmd_sent[mobile].get(epoch)
        moved = self._moved_at[mobile].get(epoch + 1)
        return sent is None or moved is None or sent <= moved

    def controls(self, epoch: int) -> dict[str, np.ndarray]:
        """Velocity each mobile executed over [epoch-1, epoch]: the command it says it moved
        with (its phi Toa's `applied`), else the command issued at epoch-1 if it was in
        time by the stamps, or the last earlier one it held. None moved with: absent."""
        out = {}
        with self._lock:
            for m, cmds in self.commands.items():
                said = self._applied[m].get(epoch)
                if said is not None and (said == -1 or said in cmds):
                    if said >= 0:
                        out[m] = cmds[said]
                    self.late_commands += said != epoch - 1 and epoch - 1 in cmds
                else:
                    for e in sorted((e for e in cmds if e <= epoch - 1), reverse=True):
                        if self.in_time(m, e):
                            out[m] = cmds[e]
                            break
                        if e == epoch - 1:
                            self.late_commands += 1
                for table in (cmds, self._cmd_sent[m], self._moved_at[m], self._applied[m]):
                    for e in [e for e in table if e < epoch - COMMAND_MEMORY]:
                        del table[e]
        return out

    def _cap(self, k: str, u: np.ndarray | None) -> np.ndarray:
        if u is None:
            return np.zeros(0)
        vmax = self.max_speeds.get(k, 0.0)
        speed = float(np.linalg.norm(u))
        return u * (vmax / speed) if vmax > 0 and speed > vmax else u

    # ------------------------------------------------------------ restart

    def resume(self, state: TrackState | None, commands: list[messages.CommandMsg],
               started_at: int, exact: bool = True) -> str | None:
        """Started mid-run: the commands the mobiles executed and the track to go on from
        (`exact`: the estimator's own exported state; else the generic part of one, from
        the last estimate; None: cold). The statuses are gated until the track agrees with
        prior-free fixes. Returns why it started cold, or None."""
        for c in commands:
            self.on_command(c.mobile, c.epoch, c.velocity, c.sent)
        why = None
        if state is not None:
            try:
                self.estimator.resume(state)
                self.resumed_from = int(state.epoch)
            except (ValueError, KeyError, TypeError, NotImplementedError,
                    msgspec.ValidationError) as err:
                why = f"its track state could not be resumed ({err})"
                self.estimator.reset(self.seed)
                state = None
        if state is None:
            need, how = COLD_CONSISTENT_EPOCHS, "started cold"
        elif exact:
            need, how = RESUMED_EPOCHS, "resumed"
        else:
            need, how = RESTART_CONSISTENT_EPOCHS, "resumed from the last estimate"
        self.gate = RestartGate(started_at, self.signal_speed, self.dim, need, how)
        return why

    def export(self) -> TrackState | None:
        """The estimator's track after the last epoch (None: it cannot hand it over)."""
        return self.estimator.export_state()

    def _reinit(self, target: np.ndarray | None,
                mobiles: dict[str, tuple[np.ndarray, np.ndarray | None]]) -> bool:
        """Put emitters at new positions through the estimator contract: its state with
        those replaced, resumed from its generic part (the target at rest, its velocity
        and covariance as at a start; a mobile with the fix's covariance)."""
        st = self.estimator.export_state()
        if st is None:
            return False
        st = msgspec.structs.replace(st, estimator="", extra={}, mobiles=dict(st.mobiles),
                                     mobiles_cov=dict(st.mobiles_cov))
        if target is not None:
            st.position, st.velocity = vec(target), [0.0] * len(target)
            st.covariance = None
        for k, (z, cov) in mobiles.items():
            st.mobiles[k] = vec(z)
            if cov is None:
                st.mobiles_cov.pop(k, None)
            else:
                st.mobiles_cov[k] = mat(cov)
        self.estimator.reset(self.seed)
        self.estimator.resume(st)
        return True

    # ------------------------------------------------------------ estimation

    def estimate(self, closed: ClosedEpoch) -> Estimate:
        data = EpochData(epoch=closed.epoch, time=closed.epoch * self.dt, samples=closed.samples)
        t0 = time.perf_counter()
        controls = self.controls(closed.epoch)
        heard = {k for k in self.mobiles if any(k in (x.receiver, x.emitter)
                                                for x in closed.samples)}
        back = [k for k in heard if k in self._heard
                and closed.epoch - self._heard[k][0] > ABSENT_EPOCHS]
        if back and self._prev is not None:
            self._reacquire(back, closed, controls)
        est = self.estimator.step(data, controls, closed.expected)
        if not est.solve_s:
            est.solve_s = time.perf_counter() - t0
        mark_partial(est, closed)
        self._prev = est
        for k in heard:
            if k in est.mobiles:
                self._heard[k] = (closed.epoch, np.asarray(est.mobiles[k], float).copy())
        held = False
        if self.gate is not None:
            was = est.status
            reinit = self.gate.apply(est, closed)
            held = was == STATUS_OK and est.status != STATUS_OK
            if reinit:
                tgt = reinit.pop(est.target, None)
                self._reinit(None if tgt is None else tgt.position,
                             {k: (f.position, f.covariance) for k, f in reinit.items()
                              if f.position is not None})
        self._count(est, closed, held)
        return est

    # reasons counted in `disrupted` (health, and so the runner's verdict): an epoch
    # degraded by samples that came after its deadline is counted by reason ("late") but
    # disrupts nothing by itself: on a loaded 2-core host a few samples of a normal run
    # miss the deadline (3 late, 3 degraded epochs of 30 at load 3), which is the
    # degraded mode working, and the run's late count already says so
    NOT_DISRUPTING = frozenset({"late"})

    def disrupted_epochs(self) -> int:
        """Epochs not "ok" for fusion's own reasons (NOT_DISRUPTING left out)."""
        return sum(n for why, n in self.disrupted.items() if why not in self.NOT_DISRUPTING)

    def _count(self, est: Estimate, closed: ClosedEpoch, held: bool) -> None:
        """What disrupted this epoch, if fusion's own doing (not a missing receiver): an
        epoch nobody's samples reached ("empty"), held by the restart gate ("gated"),
        samples late for the epoch ("late"), predicted though samples came ("predicted")."""
        if closed.stored:
            self.recovered += 1
        why = None
        if closed.reason == "empty":
            why = "empty"
        elif held:
            why = "gated"
        elif est.status == STATUS_PREDICTED and not closed.missing:
            why = "predicted"
        elif est.status == STATUS_DEGRADED and "late/missing samples" in (est.detail or ""):
            why = "late"
        if why is not None:
            self.disrupted[why] = self.disrupted.get(why, 0) + 1

    def _reacquire(self, back: list[str], closed: ClosedEpoch,
                   controls: dict[str, np.ndarray]) -> None:
        """Mobiles heard again after more than ABSENT_EPOCHS epochs of silence (a restart,
        a lost link): their dead-reckoned tracks are unverified. Each goes on from the
        candidate nearest its prior-free fix: the dead-reckoned track (it kept moving), or
        where it was last heard (it stood still, as a restarted mobile does: see
        services/mobile), or the fix itself when neither agrees; the statuses are gated
        until the whole track agrees again (RestartGate)."""
        if self._prev is None:
            return
        fixes = prior_free_fixes(closed.samples, self.signal_speed, self.dim)
        new: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        hows = []
        for k in back:
            u = controls.get(k)
            step = self.dt * self._cap(k, np.asarray(u, float)) if u is not None else 0.0
            prev = np.asarray(self._prev.mobiles[k], float)
            cands = {"dead-reckoned": prev + step, "where last heard": self._heard[k][1]}
            fix = fixes.get(k)
            cov = None
            if fix is None:
                how, z = "where last heard", cands["where last heard"]
            else:
                how, z = min(cands.items(), key=lambda c: np.linalg.norm(c[1] - fix.position))
                if np.linalg.norm(z - fix.position) / fix_sigma(fix) > GATE_RATIO:
                    how, z, cov = "prior-free fix", fix.position, fix.covariance
            new[k] = (z - step, cov)  # the tracker's step adds this epoch's command
            hows.append(f"{k} ({how})")
            self.reacquired.append((closed.epoch, k, how))
        self._reinit(None, new)
        if self.gate is None or self.gate.open:
            self.gate = RestartGate(closed.epoch, self.signal_speed, self.dim,
                                    COLD_CONSISTENT_EPOCHS,
                                    "heard again after a silence: " + ", ".join(hows))

    @staticmethod
    def warm_up(sc: Scenario, name: str) -> None:
        """Solve two synthetic epochs (another seed) on a throwaway estimator: the first
        solve of a process imports and compiles (~100 ms), which would make epoch 0's
        estimate, and so the mobiles' first command, late."""
        from ...estimators import for_scenario
        from ...simulator import simulate_run

        simulate_run(sc, name, seed=sc.seed + 104729, estimator=for_scenario(sc, name), epochs=2)


def mark_partial(est: Estimate, closed: ClosedEpoch) -> None:
    """`missing` lists receivers that sent nothing; an anchor that reported the target but
    whose sample of a mobile was late is not in it. Such an epoch is not "ok": make it
    "degraded" and say which pairs were absent (receivers that sent nothing are already
    in `missing`). The estimators' own statuses are left alone otherwise."""
    gone = set(closed.missing)
    partial = [p for p in closed.missing_pairs if p[0] not in gone]
    if not partial or est.status != STATUS_OK:
        return
    est.status = STATUS_DEGRADED
    what = "late/missing samples: " + ", ".join(f"{r}<-{e}" for r, e in partial)
    est.detail = f"{est.detail}; {what}" if est.detail else what
