"""The runner's own Zenoh session: what it hears (estimates, the truth, liveliness tokens)
and what it asks (the services' health queryables)."""

from __future__ import annotations

import threading
import time
from typing import Any

import zenoh

from .. import messages, transport
from ..model import TARGET_ID
from .base import RunState, cpu_seconds

POLL_S = 0.25  # every service's health is asked this often (liveness)
POLL_TIMEOUT_S = 0.4  # ... and a reply later than this is not waited for


class Watcher(RunState):
    """Opens the session, keeps the estimates, truth and tokens it hears, polls health."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._gone: dict[str, float] = {}  # token lost at (not yet reported)
        self._stopping: set[str] = set()  # services that announced a planned stop
        self._subs: list[Any] = []
        self._poller: threading.Thread | None = None
        self._recorder_seen = 0.0  # when the recorder last answered
        self._recorder_misses = 0  # health queries in a row it did not answer
        self.answered: dict[str, float] = {}  # service/id -> when it last answered
        self.longest_gap: dict[str, float] = {}  # ... the longest time between two answers

    def open_session(self) -> None:
        me = next(n for n in self.table if not n.process)
        ident = transport.secure_identity(self.secure_dir, me.service, me.ident)
        listen = None if ident is not None else [transport.DEFAULT_LISTEN]
        self.session = session = zenoh.open(transport.zenoh_config(
            "peer", [self.router], listen, secure=ident,
            secure_mode=self.secure_mode or transport.SECURE_CLIENT))
        self._subs = [
            session.declare_subscriber(self.keys.estimate_all(), self._on_estimate),
            session.declare_subscriber(self.keys.truth_all(), self._on_truth),
            session.liveliness().declare_subscriber(self.keys.health_all(), self._on_alive,
                                                    history=True),
        ]
        self._poller = threading.Thread(target=self._poll_health, daemon=True,
                                        name="health-poll")
        self._poller.start()

    def _decoded(self, sample: zenoh.Sample) -> Any:
        if transport.payload_problem(sample) is not None:
            return None
        try:
            return messages.decode_sample(str(sample.key_expr), sample.payload.to_bytes(),
                                          self.run_id, self.sc.dimension)
        except messages.InvalidMessage:
            return None

    def _on_estimate(self, sample: zenoh.Sample) -> None:
        msg = self._decoded(sample)
        if msg is None or not 0 <= msg.epoch < self.epochs:
            return  # a spoofed epoch beyond the run is not progress
        if self.t_first_estimate is None:
            self.t_first_estimate = time.time()
        self.estimates[msg.epoch] = msg

    def _on_truth(self, sample: zenoh.Sample) -> None:
        msg = self._decoded(sample)
        if msg is None or not 0 <= msg.epoch < self.epochs:
            return
        if self.t_clock is None and msg.emitter == TARGET_ID:
            self.t_clock = time.time()
        self.truth.setdefault(msg.emitter, {})[msg.epoch] = list(msg.position)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            pk = messages.parse_key(key)
        except messages.InvalidMessage:
            leaving = messages.announced_stop(key)
            if leaving is not None and sample.kind == zenoh.SampleKind.PUT:
                self._stopping.add(leaving)
            return
        who = f"{pk.service}/{pk.ident}"
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.add(who)
            self._gone.pop(who, None)
            self._stopping.discard(who)  # back (restarted)
            self._note_start_cpu(who)
        else:
            self._alive.discard(who)
            self._gone.setdefault(who, time.time())

    def _note_start_cpu(self, who: str) -> None:
        """The CPU time a process had spent when all its services were ready: the cost of
        its start (imports, set-up), measured by the kernel, not a clock."""
        owner = self.owner_of.get(who)
        c = self.children.get(owner) if owner is not None else None
        if c is None or c.proc is None or c.start_cpu_s is not None:
            return
        if c.healths <= self._alive:
            c.start_cpu_s = cpu_seconds(c.proc.pid)

    def _poll_health(self) -> None:
        """Every service's health, POLL_S apart: one query on every health key, replies
        taken as they come (no consolidation: a frozen service only delays the end of the
        query to its timeout). A reply is the service's proof of life (`answered`); the
        replies of fusion, the target and the recorder are the runner's view of them."""
        while self.session is not None and self.phase not in ("stopping", "stopped"):
            t0 = time.time()
            got = self.poll_once()
            took = time.time() - t0
            if took > 1.0 and self.phase == "running":  # the runner's own side of a silence
                self.say("launch", f"health poll took {took:.1f} s ({len(got)} answers)")
            if "recorder/0" in got:
                self.recorder_status = got["recorder/0"]
                self._recorder_seen = time.time()
                self._recorder_misses = 0
            else:
                self._recorder_misses += 1
            if self.stop.wait(max(0.05, POLL_S - (time.time() - t0))):
                return

    def poll_once(self, timeout: float = POLL_TIMEOUT_S) -> dict[str, dict]:
        """Ask every service for its health once: {service/id: reply}."""
        out: dict[str, dict] = {}
        if self.session is None:
            return out
        try:
            replies = self.session.get(self.keys.health_all(), timeout=timeout,
                                       consolidation=transport.NO_CONSOLIDATION)
            for rep in replies:
                if rep.ok is None:
                    continue
                try:
                    pk = messages.parse_key(str(rep.ok.key_expr))
                    reply = messages.unpack(rep.ok.payload.to_bytes())
                except Exception:  # a malformed reply is no proof of life
                    continue
                if not isinstance(reply, dict):
                    continue
                who = f"{pk.service}/{pk.ident}"
                out[who] = reply
                now = time.time()
                if who in self.answered and self.phase == "running":
                    gap = now - self.answered[who]
                    self.longest_gap[who] = max(self.longest_gap.get(who, 0.0), gap)
                self.answered[who] = now
        except Exception:
            pass
        self._take(out)
        return out

    def _take(self, got: dict[str, dict]) -> None:
        if "fusion/0" in got:
            self.fusion_status = got["fusion/0"]
        if "target/0" in got:
            self.target_status = got["target/0"]

    def tokens(self) -> set[str]:
        """service/id of every liveliness token of the run."""
        out: set[str] = set()
        if self.session is None:  # not open yet: nobody can be asked
            return out
        try:
            for rep in self.session.liveliness().get(self.keys.health_all(), timeout=0.5):
                if rep.ok is None:
                    continue
                try:
                    pk = messages.parse_key(str(rep.ok.key_expr))
                except messages.InvalidMessage:
                    continue  # "<health key>/stopping": not a service of its own
                out.add(f"{pk.service}/{pk.ident}")
        except Exception:
            pass
        return out

    def _query(self, service: str, ident: str = "0") -> dict | None:
        if self.session is None:  # not open yet: nobody can be asked
            return None
        try:
            for rep in self.session.get(self.keys.health(service, ident), timeout=0.3,
                                        consolidation=transport.NO_CONSOLIDATION):
                if rep.ok is not None:
                    reply: dict = messages.unpack(rep.ok.payload.to_bytes())
                    return reply
        except Exception:
            pass
        return None

    def query_fusion(self) -> dict:
        self.fusion_status = self._query("fusion") or self.fusion_status
        return self.fusion_status

    def target_finished(self) -> bool:
        """The target emitted every epoch: it exited 0, or it is lingering in state done."""
        proc = self.children["target"].proc
        if proc is None:
            return False
        if proc.poll() is not None:
            return proc.returncode == 0
        if self.target_status.get("state") != "done" and self.session is not None:
            self.target_status = self._query("target") or self.target_status
        return self.target_status.get("state") == "done"

    def _close_session(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
