"""`FusionNode`: fusion's Zenoh side around the library objects (assembler, clock, core).

Zenoh callbacks only hand samples to the assembler (under one lock) and wake the loop; the
loop (a worker thread: the main thread stays free for SIGTERM) closes epochs, estimates,
publishes the Estimate and the track state (`toatrack/<run>/state/fusion/<target>`), and
fetches from the run's store what it missed (a restart, a stall, a cut link). A stall of
fusion itself (SIGSTOP, a starved host) is noticed by `StallWatch`; the liveliness tokens
that go right after it are fusion's own link being re-made, not every anchor lost.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ... import messages, transport
from ...estimators.base import TrackState
from ...model import STATUS_OK, TARGET_ID
from ...scenario import Scenario
from ..state import data_publisher, fetch
from .assembler import HOLD_EPOCHS, ClosedEpoch, EpochAssembler
from .clock import FusionClock
from .core import FusionCore, state_of_estimate
from .track import state_from_message, state_message

IDLE_S = 0.5  # longest wait of the loop with nothing pending (samples wake it)
STALL_S = 0.5  # the watch's tick later than this: fusion was stopped or starved
LINK_GRACE_S = 2.0  # tokens gone this soon after a stall: our own link, not the anchors
BACKFILL_TIMEOUT_S = 1.0  # the store's answer to a backfill


class StallWatch(threading.Thread):
    """Ticks every 50 ms; a tick much later than that is a stall of this process."""

    def __init__(self, stop: threading.Event, log: logging.Logger | None = None):
        super().__init__(daemon=True, name="stall-watch")
        self.stop = stop
        self.log = log
        self.last = time.monotonic()
        self.stalls: list[tuple[float, float]] = []  # the last ones: (monotonic end, seconds)
        self.count = 0  # stalls seen
        # the loop checks too, so that a stall is known before it closes anything
        self._lock = threading.Lock()

    def run(self) -> None:
        self.last = time.monotonic()  # started now: the time before is not a stall
        while not self.stop.wait(0.05):
            self.check()

    def check(self) -> float | None:
        """Record a stall if the last tick is too old; its length, if one ended now."""
        with self._lock:
            now = time.monotonic()
            gap = now - self.last
            self.last = now
            if gap <= STALL_S:
                return None
            self.stalls.append((now, gap))
            del self.stalls[:-10]
            self.count += 1
        if self.log is not None:
            self.log.warning("fusion was stalled for %.1f s (stopped or starved)", gap)
        return gap

    def stalled_within(self, seconds: float) -> bool:
        """Stalled right now (no tick for STALL_S), or a stall ended `seconds` ago or less."""
        now = time.monotonic()
        return now - self.last > STALL_S or any(now - end <= seconds for end, _ in self.stalls)


class Republisher:
    """What fusion published around a stall of its own may have gone into a link the router
    had already closed (its lease ran out while the process was stopped): once a round
    trip to the run works again, those payloads are published again (a consumer takes an
    estimate of an epoch it has as a replacement: the same one)."""

    KEEP = 64  # recent puts remembered

    def __init__(self, svc: transport.Service):
        self.svc = svc
        self.recent: collections.deque[tuple[float, Any, bytes]] = collections.deque(
            maxlen=self.KEEP)  # (monotonic time, publisher, payload)
        self.done = 0  # payloads published again

    def put(self, pub: Any, payload: bytes) -> None:
        pub.put(payload)
        self.recent.append((time.monotonic(), pub, payload))

    def after_stall(self, began: float, deadline_s: float = 10.0) -> None:
        threading.Thread(target=self._again, args=(began, deadline_s), daemon=True,
                         name="republish").start()

    def _again(self, began: float, deadline_s: float) -> None:
        end = time.monotonic() + deadline_s
        while self.svc.running() and time.monotonic() < end:
            if self.svc.query_health("recorder", timeout=0.5):  # the link works again
                now = time.monotonic()
                again = [(pub, pl) for t, pub, pl in list(self.recent) if began <= t <= now]
                for pub, pl in again:
                    pub.put(pl)
                self.done += len(again)
                self.svc.log.info("published again the %d messages of fusion's stall",
                                  len(again))
                return
            self.svc.stop.wait(0.2)


@dataclass
class Counts:
    """What fusion's health reply reports about its estimates."""

    estimated: int = 0
    last_epoch: int = -1
    by_status: dict[str, int] = field(default_factory=dict)


class FusionNode:
    """One fusion service: subscriptions, clock, assembler, core, publishers, the loop.

    One target today; the per-target pieces (assembler, core, publishers) are held by
    target id so that several targets (issue 18) each get their own."""

    def __init__(self, svc: transport.Service, sc: Scenario, core: FusionCore,
                 deadline_s: float, wall_interval: float, target: str = TARGET_ID):
        self.svc, self.sc, self.core, self.target = svc, sc, core, target
        self.deadline_s = float(deadline_s)
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.clock = FusionClock(wall_interval)
        self.asm = EpochAssembler(deadline_s, sc.mobile_ids, target=target, clock=self.clock,
                                  backfill=True)
        self.counts = Counts()
        self.watch = StallWatch(svc.stop, svc.log)
        self.leaving: set[str] = set()  # anchors that announced a planned stop
        self.link_drops = 0  # anchor tokens that went with our own link (after a stall)
        self._drops_logged = -1
        self.backfills: list[dict] = []  # what the store answered each time it was asked
        self.error: BaseException | None = None  # what ended the loop, if not a stop
        self.out = Republisher(svc)
        self.startup: dict = {}  # where the start went (StartTimes.summary)
        self._stalls_seen = 0
        self._subs: list[Any] = []
        # the estimates with a cache (services/state.py: zenoh.ext): a restarted recorder
        # or a late observer takes the ones it missed; the track state needs none (the
        # run's store keeps it, and no cache outlives its publisher)
        self.est_pub = data_publisher(svc.session, svc.keys.estimate(target),
                                      messages.ENCODINGS[messages.ESTIMATE],
                                      transport.RELIABLE_CC)
        self.state_pub = svc.session.declare_publisher(
            svc.keys.state(target), encoding=messages.ENCODINGS[messages.STATE])

    # ------------------------------------------------------------ callbacks

    def subscribe(self) -> None:
        svc, dim = self.svc, self.sc.dimension
        self._subs = [
            svc.session.declare_subscriber(
                svc.keys.toa_all(), transport.receive(svc, messages.TOA, dim, self.on_toa)),
            svc.session.declare_subscriber(
                svc.keys.cmd_all(), transport.receive(svc, messages.COMMAND, dim, self.on_cmd)),
            svc.session.liveliness().declare_subscriber(
                f"{svc.keys.health_all('anchor')}/**", self.on_alive, history=True),
        ]

    def on_toa(self, msg: messages.Toa, _s: object = None) -> None:
        asm = self.asm
        if msg.receiver in self.core.commands:  # before the epoch can close on it
            self.core.on_moved(msg.receiver, msg.epoch, msg.sent,
                               msg.applied if isinstance(msg.applied, int) else None)
        with self.lock:
            new = msg.epoch not in asm.pending
            verdict = asm.add(msg.epoch, msg.sample())
            expected = asm.expected_epoch()
            # wake the loop only when there is something for it to do: a new epoch (its
            # deadline to schedule) or a complete one (one wake-up per sample would have it
            # fight the callback threads for the GIL 31x an epoch)
            ready = verdict == "accepted" and (new or asm.complete_now(msg.epoch))
        if verdict == "accepted":
            if ready:
                self.wake.set()
            return
        self._refuse(msg, verdict, expected)

    def _refuse(self, msg: messages.Toa, verdict: str, expected: int) -> None:
        """Count (and raise, for transport.receive to count as dropped) a refused sample."""
        if verdict == "out-of-window":
            raise (messages.out_of_window(msg.epoch, expected, self.asm.window)
                   or messages.InvalidMessage("epoch-out-of-window"))
        if verdict == "ahead":
            raise messages.InvalidMessage(
                "ahead-of-clock", f"epoch {msg.epoch}, the run is at {self.clock_epoch()}")
        if verdict == "late":
            self.svc.counters.count_late(messages.TOA)
        if verdict == "conflict":
            if self.asm.conflicts.get(msg.receiver) == 1:
                self.svc.log.warning("%s reported from a second position %s: a duplicate "
                                     "anchor id? its samples are refused (the first "
                                     "position stays)", msg.receiver,
                                     list(msg.receiver_position or []))
            raise messages.InvalidMessage("duplicate-id", msg.receiver)

    def clock_epoch(self) -> int | None:
        return self.clock.epoch_at(time.time())

    def on_cmd(self, msg: messages.CommandMsg, _s: object = None) -> None:
        with self.lock:
            expected = self.asm.expected_epoch()
            now_epoch = self.clock_epoch()
        err = messages.out_of_window(msg.epoch, expected, self.asm.window)
        if err is not None:
            raise err
        if now_epoch is not None and msg.epoch > now_epoch + HOLD_EPOCHS:
            raise messages.InvalidMessage("ahead-of-clock",
                                          f"epoch {msg.epoch}, the run is at {now_epoch}")
        # whether the vehicle executed it is decided by the stamps (FusionCore.controls)
        self.core.on_command(msg.mobile, msg.epoch, msg.velocity, msg.sent)

    def on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        up = sample.kind == zenoh.SampleKind.PUT
        try:
            pk = messages.parse_key(key)
        except messages.InvalidMessage:
            who = messages.announced_stop(key)
            if who is not None and up:
                self.leaving.add(who)
            return
        if pk.service != "anchor":
            return
        who = f"anchor/{pk.ident}"
        if up:
            self.leaving.discard(who)
            with self.lock:
                if self.asm.discover(who):
                    self.svc.log.info("discovered %s", who)
        else:
            self._anchor_gone(who)

    def _anchor_gone(self, who: str) -> None:
        log = self.svc.log
        if who in self.leaving or not self.svc.running():
            log.info("%s left (planned stop)", who)
            with self.lock:
                self.asm.forget(who, planned=True)
            return
        if self.watch.stalled_within(LINK_GRACE_S):
            self.link_drops += 1
            if self._drops_logged != self.watch.count:  # once per stall
                self._drops_logged = self.watch.count
                log.warning("anchor tokens went right after fusion's own stall: its link to "
                            "the run was re-made (%s and others: not marked lost)", who)
            return
        with self.lock:
            phantom = self.asm.forget(who)
        if phantom:  # a token that never came with a sample: nothing to wait for
            log.warning("%s's token went before any sample from it: forgotten", who)
        else:
            log.warning("%s lost (liveliness token gone)", who)

    # ------------------------------------------------------------ health

    def status(self) -> dict:
        now = time.time()
        with self.lock:
            out = self.asm.status(now)
        core = self.core
        out.update(estimated=self.counts.estimated, last_epoch=self.counts.last_epoch,
                   degraded=self.counts.by_status.get("degraded", 0),
                   predicted=self.counts.by_status.get("predicted", 0),
                   estimator=getattr(core.estimator, "name", "?"),
                   deadline_ms=self.deadline_s * 1e3, inherited=core.inherited,
                   reacquired=core.reacquired[-10:],
                   disrupted=core.disrupted_epochs(),
                   disrupted_reasons=dict(core.disrupted), recovered=core.recovered,
                   late_commands=core.late_commands,
                   resumed_from=core.resumed_from, link_drops=self.link_drops,
                   stalls=[round(s, 3) for _, s in self.watch.stalls],
                   republished=self.out.done, startup=self.startup,
                   backfills=self.backfills[-5:])
        if core.gate is not None:
            out["restart_gate"] = core.gate.summary()
        return out

    # ------------------------------------------------------------ the run's store

    def catch_up(self, restart_at: int) -> None:
        """Started mid-run: the newest track state (or else the last estimate) and the
        commands from the run's store; the missed epochs' samples come by backfill, from
        the epoch after that state. Without a store: cold, at the run's epoch."""
        svc, dim, log = self.svc, self.sc.dimension, self.svc.log
        state, exact = self._newest_state(), True
        if state is None:
            est = [m for m in fetch(svc, svc.keys.estimate(self.target), messages.ESTIMATE, dim)
                   if isinstance(m, messages.EstimateMsg)]
            state = state_of_estimate(max(est, key=lambda m: m.epoch)) if est else None
            exact = False
        if state is not None and state.epoch < restart_at - self.asm.window:
            state = None  # too old to go on from: the store keeps no samples that far back
        since = 0 if state is None else max(0, state.epoch - 1)
        cmds = [m for m in fetch(svc, svc.keys.cmd_all(), messages.COMMAND, dim, since=since)
                if isinstance(m, messages.CommandMsg)]
        why = self.core.resume(state, cmds, restart_at, exact=exact)
        with self.lock:
            if state is not None and why is None:
                self.asm.start_epoch = self.asm.next_epoch = state.epoch + 1
                # every epoch the predecessor estimated (the runner checks the run's
                # estimates against estimated + inherited)
                self.core.inherited = state.epoch + 1
            else:
                self.asm.start_epoch = restart_at
                self.asm.next_epoch = None
        if state is not None and why is None:
            log.info("restarted at epoch %d: resuming from the %s of epoch %d and %d "
                     "commands kept by the run's store", restart_at,
                     "track state" if exact else "estimate", state.epoch, len(cmds))
        else:
            log.warning("restarted at epoch %d with no usable state from the run's store%s: "
                        "starting cold (statuses gated until the track agrees with "
                        "prior-free fixes)", restart_at, f" ({why})" if why else "")

    def _newest_state(self) -> TrackState | None:
        got = [m for m in fetch(self.svc, self.svc.keys.state(self.target), messages.STATE,
                                self.sc.dimension) if isinstance(m, messages.TrackStateMsg)]
        return state_from_message(max(got, key=lambda m: m.epoch)) if got else None

    def backfill(self, since: int) -> None:
        """Epochs from `since` are gaps (nobody's samples reached us): take the samples the
        run's store kept for them (duplicates of what came live are ignored)."""
        t0 = time.time()
        toas = [m for m in fetch(self.svc, self.svc.keys.toa_all(), messages.TOA,
                                 self.sc.dimension, since=since, timeout=BACKFILL_TIMEOUT_S)
                if isinstance(m, messages.Toa)]
        added = 0
        with self.lock:
            for t in toas:
                if t.receiver in self.core.commands:
                    self.core.on_moved(t.receiver, t.epoch, t.sent)
                if self.asm.add(t.epoch, t.sample(), stamp=t.sent) == "accepted":
                    added += 1
            upto = max([since, *(t.epoch for t in toas)])
            self.asm.backfilled(upto)
        self.backfills.append({"since": since, "upto": upto, "samples": added,
                               "s": round(time.time() - t0, 3)})
        self.svc.log.info("epochs from %d were gaps: %d samples taken from the run's store "
                          "(%.0f ms)", since, added, 1e3 * (time.time() - t0))

    # ------------------------------------------------------------ the loop

    def run(self) -> None:
        """The loop; an exception ends it (kept in `error`, logged) and stops the service."""
        try:
            self._loop()
        except BaseException as exc:
            self.error = exc
            self.svc.log.exception("fusion's loop failed")
            self.svc.stop.set()

    def _loop(self) -> None:
        """Until stopped: wait for a due epoch (or a wake-up), estimate, publish."""
        svc, asm = self.svc, self.asm
        while svc.running():
            with self.lock:
                nd = asm.next_due()
            wait = IDLE_S if nd is None else min(IDLE_S, max(0.0, nd - time.time()))
            self.wake.wait(wait)
            self.wake.clear()
            self.watch.check()  # before closing anything: a stall of ours is known
            if self.watch.count != self._stalls_seen:
                self._stalls_seen = self.watch.count
                end, gap = self.watch.stalls[-1]
                self.out.after_stall(end - gap - 1.0)
            with self.lock:
                closed = asm.due()
                want = asm.want_backfill
            self.publish(closed)
            if want is not None:
                self.backfill(want)
                self.wake.set()

    def publish(self, closed: list[ClosedEpoch]) -> None:
        for c in closed:
            payload = self._estimate(c)
            if payload is None:
                continue
            self.out.put(self.est_pub, payload)
            state = self.core.export()
            if state is not None:
                self.out.put(self.state_pub,
                             messages.encode(state_message(self.svc.run, state)))

    def _estimate(self, c: ClosedEpoch) -> bytes | None:
        """One epoch's estimate, encoded and checked as a receiver would; None if it
        failed (counted, logged)."""
        svc = self.svc
        try:
            est = self.core.estimate(c)
            latency = 0.0 if c.first_arrival is None else time.time() - c.first_arrival
            msg = messages.EstimateMsg.from_estimate(svc.run, est, latency)
            payload = messages.encode(msg)
            messages.decode(messages.ESTIMATE, payload, svc.run, self.sc.dimension)
        except messages.InvalidMessage as err:  # e.g. no fix yet: NaN position
            svc.counters.drop("estimate-out", err, svc.keys.estimate(self.target))
            return None
        except Exception:
            svc.log.exception("estimator failed on epoch %d", c.epoch)
            return None
        n = self.counts
        n.estimated += 1
        n.last_epoch = c.epoch
        if est.status != STATUS_OK:
            n.by_status[est.status] = n.by_status.get(est.status, 0) + 1
        return payload

    def start(self, wait_for: list[str], wait_timeout: float, times: Any = None) -> None:
        """Subscribe, wait for the peers, go ready; mid-run, resume from the store.
        `times` (StartTimes): where the start went, logged and in the health reply."""
        svc = self.svc
        self.subscribe()
        svc.on_stop.append(self.wake.set)
        svc.wait_for(wait_for, wait_timeout)
        if times is not None:
            times.mark("peers")
        svc.ready(self.status)
        self.watch.start()
        restart_at = svc.run_epoch()  # > -1 only when (re)started mid-run
        if restart_at >= 0:
            self.catch_up(restart_at)
            self.wake.set()
        if times is not None:
            times.mark("resume" if restart_at >= 0 else "ready")
            self.startup = times.summary()
            svc.log.info("start-up: %s", ", ".join(f"{k} {v:g} s" if k != "cpu" else
                                                    f"CPU {v:g} s"
                                                    for k, v in self.startup.items()))

    def close(self) -> None:
        for s in [*self._subs, self.est_pub]:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
