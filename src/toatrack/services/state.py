"""The run's recent state for services restarted mid-run: what Zenoh keeps, and what only a
peer that outlives the restarts can keep.

A restarted service cannot recover what died with its process: a mobile its vehicle's
position, fusion its track and the samples of the epochs it was down for, the recorder
the epochs it did not record. Two things keep them:

  * **the publishers' caches (zenoh.ext)**: every data key of the run is published by an
    advanced publisher (`data_publisher`, `DataPublishers`) that keeps its last `DEPTH`
    samples, numbers them and answers history queries. A restarted fusion takes the TOAs
    and commands it missed from the anchors' and the navigator's caches (`fetch`); the
    recorder is an advanced subscriber with history: restarted, it takes the epochs it was
    down for from every publisher's cache. Zenoh does this in its own runtime;
    the run's access policy grants each role the `@adv` keys of its own data
    (topology.access_policy).
  * **the run's store (`RecentStore`, in the recorder)**: no cache outlives its publisher,
    so what a restarted publisher needs of its own past is kept by the recorder, which
    already receives and validates every message: the estimates and fusion's track state
    (`estimate/**`, `state/**`: a restarted fusion resumes from them) and the mobiles'
    emissions (`truth/mobile/*`: where a restarted mobile's vehicle stands). It answers a
    Zenoh get on those keys, as a Zenoh storage does, from the callback threads.

A restarted fusion resumes its predecessor's track state (`state/fusion/<target>`, else
the last estimate) and estimates the epochs it missed, in order, from the TOAs since
(`?since=<epoch>`); the same samples fill any gap of a running fusion (a stall, a cut
link).

`fetch` asks both and validates each reply like a published message. When nothing
answers (a double fault), the service starts cold (fusion then gates its statuses until
its track agrees with prior-free fixes). TOATRACK_ADVANCED=0 in the environment turns the
caches off (plain publishers: the A/B of benchmarks/reliability.py).
"""

from __future__ import annotations

import collections
import logging
import os
import threading
from typing import Any

import zenoh
import zenoh.ext as zx

from .. import messages

DEPTH = messages.EPOCH_WINDOW  # epochs kept per key: a catch-up never reaches further back
# samples a publisher's cache keeps per key, and a restarted recorder asks for: four epoch
# windows (51 s at 5x), so that a recorder restarting on a loaded host (13.5 s measured at
# load 29) still finds every epoch it was down for; ~300 B a sample
CACHE_DEPTH = 4 * DEPTH
SINCE = "since"  # selector parameter: every kept message with epoch >= since
ADV = "@adv"  # zenoh.ext's verbatim chunk (caches, liveliness of advanced publishers)
ENV_ADVANCED = "TOATRACK_ADVANCED"  # "0": plain publishers, no caches (benchmarks)
# the store keeps what no publisher's cache outlives (the keys under the run prefix, by
# their first chunks): fusion's estimates and track state, the mobiles' emissions; the
# target's truth is never served (fusion must never read truth)
STORE_KEYS = ("estimate/**", "state/**", "truth/mobile/*")

log = logging.getLogger("toatrack.state")

# a cache's replies (history, recovery) yield to the live data and are dropped, not
# waited for, on a congested link: a restarted recorder taking thousands of them at once
# must never block a publisher's live puts (the run's data travels with BLOCK, and a
# router passes a blocked link's back-pressure on to the publishers)
HISTORY_REPLIES = zx.RepliesConfig(congestion_control=zenoh.CongestionControl.DROP,
                                   priority=zenoh.Priority.DATA_LOW)


def advanced() -> bool:
    """Whether data keys are published with caches (zenoh.ext): the default."""
    return os.environ.get(ENV_ADVANCED, "1") not in ("0", "false", "no")


def adv_keys(key_expr: str) -> str:
    """The key expression of zenoh.ext's caches and tokens for the keys of `key_expr`
    (`**` does not match the verbatim `@adv` chunk): a/** -> a/**/@adv/**, a/b -> a/b/@adv/**."""
    if key_expr.endswith("/**"):
        return f"{key_expr[:-3]}/**/{ADV}/**"
    return f"{key_expr}/{ADV}/**"


def served_keys(keys: messages.Keys) -> list[str]:
    """The key expressions the store answers on (its queryables)."""
    return [f"{keys.prefix}/{k}" for k in STORE_KEYS]


# --------------------------------------------------------------------------- publishers


def data_publisher(session: zenoh.Session, key: str, encoding: str,
                   congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
                   depth: int = CACHE_DEPTH) -> Any:
    """A publisher for one data key: an advanced one (a cache of `depth` samples, sequence
    numbers, publisher detection) unless TOATRACK_ADVANCED=0. Both have put/undeclare."""
    if not advanced():
        return session.declare_publisher(key, encoding=encoding,
                                         congestion_control=congestion_control)
    return zx.declare_advanced_publisher(
        session, key, encoding=encoding, congestion_control=congestion_control,
        cache=zx.CacheConfig(depth, replies_config=HISTORY_REPLIES),
        sample_miss_detection=zx.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None),
        publisher_detection=True)


class DataPublishers:
    """One data publisher per key, declared on its first put (an anchor's keys depend on
    the emitters it hears)."""

    def __init__(self, session: zenoh.Session, encoding: str,
                 congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
                 depth: int = CACHE_DEPTH) -> None:
        self.session = session
        self.encoding = encoding
        self.congestion_control = congestion_control
        self.depth = depth
        self._pubs: dict[str, Any] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = data_publisher(self.session, key, self.encoding,
                                                   self.congestion_control, self.depth)
        pub.put(payload)

    def undeclare(self) -> None:
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._pubs.clear()


def history_subscriber(session: zenoh.Session, key_expr: str, callback: Any, *,
                       max_age_s: float | None = None, depth: int = CACHE_DEPTH) -> Any:
    """A subscriber that also takes the publishers' cached samples (up to `depth` per key,
    at most `max_age_s` old), of publishers already there and of those that come later.
    A plain subscriber with TOATRACK_ADVANCED=0.

    No recovery of gaps: zenoh.ext then holds a publisher's later samples back until the
    missing ones came from its cache (in order), which delayed the live ones by seconds on
    a loaded host, and a recorder stopped meanwhile lost them (measured: see
    docs/recording.md); a gap a stall leaves stays named in summary.json instead."""
    if not advanced():
        return session.declare_subscriber(key_expr, callback)
    return zx.declare_advanced_subscriber(
        session, key_expr, callback,
        history=zx.HistoryConfig(detect_late_publishers=True, max_samples=depth,
                                 max_age=max_age_s),
        subscriber_detection=False)


# --------------------------------------------------------------------------- the store


def _kept(key: str, keys_prefix: str) -> bool:
    rel = key[len(keys_prefix) + 1:] if key.startswith(keys_prefix + "/") else ""
    return any(zenoh.KeyExpr(k).intersects(zenoh.KeyExpr(rel)) for k in STORE_KEYS) \
        if rel else False


class RecentStore:
    """The last `depth` messages (by epoch) on each key the store keeps (STORE_KEYS),
    with their encoded payloads."""

    def __init__(self, depth: int = DEPTH, prefix: str | None = None) -> None:
        self.depth = int(depth)
        self.prefix = prefix  # the run prefix (None: keep by the message's kind only)
        # per key: (epoch, payload, encoding), oldest first
        self._by_key: dict[str, collections.deque[tuple[int, bytes, str]]] = {}
        self._lock = threading.Lock()
        self.served = 0  # replies sent

    def wants(self, key: str, msg: messages.Message) -> bool:
        """Whether the store keeps this message: with a run prefix, by its key
        (STORE_KEYS); without one, every data kind (a store used on its own, in tests).
        Never the target's truth."""
        if isinstance(msg, messages.Emission):
            return msg.emitter.startswith("mobile/")
        if self.prefix is not None:
            return _kept(key, self.prefix)
        return msg.kind in (messages.TOA, messages.ESTIMATE, messages.COMMAND,
                            messages.STATE)

    def keep(self, key: str, msg: messages.Message, payload: bytes,
             encoding: str | None = None) -> bool:
        """Keep a validated message; False if the store does not keep its key or it is
        older than what the key already holds (a late or replayed one)."""
        if not self.wants(key, msg):
            return False
        enc = encoding or messages.ENCODINGS.get(msg.kind, messages.MSGPACK_MIME)
        with self._lock:
            q = self._by_key.get(key)
            if q is None:
                q = self._by_key[key] = collections.deque(maxlen=self.depth)
            if q and q[-1][0] >= msg.epoch:
                return False
            q.append((int(msg.epoch), payload, enc))
        return True

    def matching(self, key_expr: str, since: int | None = None
                 ) -> list[tuple[str, bytes, str]]:
        """(key, payload, encoding) of every kept message on keys matching `key_expr`: the
        newest per key, or with `since` every one with epoch >= since (oldest first)."""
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
        for key, payload, enc in self.matching(str(query.key_expr),
                                               _since(query.parameters.get(SINCE))):
            query.reply(key, payload, encoding=enc)
            self.served += 1


def _since(raw: str | None) -> int | None:
    if raw is None:
        return None
    try:
        return int(raw)
    except ValueError:
        return None


# --------------------------------------------------------------------------- fetch


def _replies(session: zenoh.Session, selector: str, timeout: float) -> list[zenoh.Sample]:
    out = []
    for rep in session.get(selector, timeout=timeout,
                           consolidation=zenoh.ConsolidationMode.NONE,
                           accept_replies=zenoh.ReplyKeyExpr.ANY):
        if rep.ok is not None:
            out.append(rep.ok)
    return out


def fetch(svc: Any, key_expr: str, kind: str, dim: int | None, since: int | None = None,
          timeout: float = 2.0) -> list[messages.Message]:
    """What the run keeps on `key_expr` (see the module doc): the newest message per key,
    or with `since` every one with epoch >= since, from the store and the publishers'
    caches; each reply validated like a published message (what fails is counted and
    dropped), one per (key, epoch), oldest first. [] when nobody answers."""
    store = key_expr if since is None else f"{key_expr}?{SINCE}={int(since)}"
    caches = f"{adv_keys(key_expr)}?_max={1 if since is None else DEPTH}"
    seen: dict[tuple[str, int], messages.Message] = {}
    for selector in (store, caches):
        try:
            samples = _replies(svc.session, selector, timeout)
        except Exception as exc:
            svc.log.warning("state query %s failed: %s", selector, exc)
            continue
        for sample in samples:
            key = str(sample.key_expr)
            try:
                msg = messages.decode_sample(key, sample.payload.to_bytes(), svc.run, dim)
            except messages.InvalidMessage as err:
                svc.counters.drop(kind, err, key)
                continue
            if msg.kind != kind or (since is not None and msg.epoch < since):
                continue
            seen.setdefault((key, msg.epoch), msg)
    out = sorted(seen.items(), key=lambda kv: (kv[0][1], kv[0][0]))
    if since is None:  # the newest per key
        newest: dict[str, messages.Message] = {}
        for (key, _), msg in out:
            newest[key] = msg
        return list(newest.values())
    return [m for _, m in out]
