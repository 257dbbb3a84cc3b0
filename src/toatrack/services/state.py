"""The run's recent state, kept by a peer that outlives the restarts of those who need it.

A restarted service cannot recover what died with its process: a mobile its vehicle's
position, fusion its track and the samples of the epochs it was down for. The recorder
already receives and validates every message of the run (it subscribes to everything, so
keeping them costs no traffic), and its recording thread is not on the control path, so it
keeps the last `depth` messages of each key of the kinds below in memory and answers a
Zenoh get on the key itself, as a Zenoh storage does (`RecentStore`, filled and served from
the Zenoh callback threads: a busy recording thread does not delay a reply). A service
(re)started mid-run asks it (`fetch`):

  * a mobile: its own last emission (`truth/mobile/<k>`): where its vehicle stands;
  * fusion: its last track state (`state/fusion/<target>`, else the last estimate), the
    commands, and every TOA sample since (`?since=<epoch>`): it estimates the epochs it
    missed, in order, from its last track; the same samples fill any gap of a running
    fusion (a stall, a cut link).

When the recorder is down too (a double fault), nothing answers and the service starts
cold (fusion then gates its statuses until its track agrees with prior-free fixes).
"""

from __future__ import annotations

import collections
import threading

import zenoh

from .. import messages

# what is kept per key: every TOA (fusion's catch-up), the estimates and commands (fusion's
# track), the mobiles' emissions (their position); the target's truth is not served (fusion
# must never read truth, and the target does not restart)
# (the fusion branch adds its track state: the newest one per target is what a restarted
# fusion resumes from)
KEPT = (messages.TOA, messages.ESTIMATE, messages.COMMAND, messages.EMISSION, messages.STATE)
DEPTH = messages.EPOCH_WINDOW  # epochs kept per key: a catch-up never reaches further back
SINCE = "since"  # selector parameter: every kept message with epoch >= since


def served_keys(keys: messages.Keys) -> list[str]:
    """The key expressions the store answers on (its queryables)."""
    p = keys.prefix
    return [f"{p}/toa/**", f"{p}/estimate/**", f"{p}/cmd/**", f"{p}/truth/mobile/*",
            f"{p}/state/**"]


class RecentStore:
    """The last `depth` messages (by epoch) on each key, with their encoded payloads."""

    def __init__(self, depth: int = DEPTH):
        self.depth = int(depth)
        # per key: (epoch, payload, encoding), oldest first
        self._by_key: dict[str, collections.deque[tuple[int, bytes, str]]] = {}
        self._lock = threading.Lock()
        self.served = 0  # replies sent

    def keep(self, key: str, msg: messages.Message, payload: bytes) -> bool:
        """Keep a validated message; False if its kind is not kept or it is older than
        what the key already holds (a late or replayed one)."""
        if msg.kind not in KEPT or (isinstance(msg, messages.Emission)
                                    and not msg.emitter.startswith("mobile/")):
            return False
        with self._lock:
            q = self._by_key.get(key)
            if q is None:
                q = self._by_key[key] = collections.deque(maxlen=self.depth)
            if q and q[-1][0] >= msg.epoch:
                return False
            q.append((int(msg.epoch), payload, messages.ENCODINGS[msg.kind]))
        return True

    def matching(self, key_expr: str, since: int | None = None
                 ) -> list[tuple[str, bytes, str]]:
        """(key, payload, encoding) of every kept message on keys matching `key_expr`: the newest
        per key, or with `since` every one with epoch >= since (oldest first)."""
        ke = zenoh.KeyExpr(key_expr)
        with self._lock:
            items = list(self._by_key.items())
            out: list[tuple[str, bytes, str]] = []
            for key, q in items:
                if not q or not ke.intersects(zenoh.KeyExpr(key)):
                    continue
                if since is None:
                    _, payload, enc = q[-1]
                    out.append((key, payload, enc))
                else:
                    out += [(key, p, enc) for e, p, enc in q if e >= since]
        return out

    def answer(self, query: zenoh.Query) -> None:
        """Reply to a get (a Zenoh callback): see `matching`; a bad `since` is ignored."""
        since = None
        raw = query.parameters.get(SINCE)
        if raw is not None:
            try:
                since = int(raw)
            except ValueError:
                since = None
        for key, payload, enc in self.matching(str(query.key_expr), since):
            query.reply(key, payload, encoding=enc)
            self.served += 1


def fetch(svc, key_expr: str, kind: str, dim: int | None, since: int | None = None,
          timeout: float = 2.0) -> list[messages.Message]:
    """Ask the run's store (see the module doc) for what it keeps on `key_expr`; each reply
    validated like a published message (what fails is counted and dropped). [] when
    nobody answers."""
    selector = key_expr if since is None else f"{key_expr}?{SINCE}={int(since)}"
    out: list[messages.Message] = []
    try:
        replies = svc.session.get(selector, timeout=timeout,
                                  consolidation=zenoh.ConsolidationMode.NONE)
        for rep in replies:
            if rep.ok is None:
                continue
            key = str(rep.ok.key_expr)
            try:
                msg = messages.decode_sample(key, rep.ok.payload.to_bytes(), svc.run, dim)
            except messages.InvalidMessage as err:
                svc.counters.drop(kind, err, key)
                continue
            if msg.kind == kind:
                out.append(msg)
    except Exception as exc:
        svc.log.warning("state query %s failed: %s", key_expr, exc)
    return out
