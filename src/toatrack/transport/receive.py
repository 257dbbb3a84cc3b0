"""The receiving end of every subscriber: a callback that checks size and encoding before
decoding, validates, counts what it drops and never lets a handler's exception reach the
Zenoh thread (network input is untrusted)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from .. import messages
from .service import Service

# encodings a receiver takes: none declared (a bare put's zenoh/bytes) or msgpack's
MSGPACK_MIMES = frozenset({messages.MSGPACK_MIME, "application/msgpack", "application/x-msgpack"})


def payload_problem(sample: zenoh.Sample) -> messages.InvalidMessage | None:
    """Why a sample must be dropped before decoding: a payload over
    messages.MAX_PAYLOAD_BYTES ("too-large", measured with len(ZBytes), which copies
    nothing), or a declared encoding that is not msgpack ("wrong-encoding")."""
    size = len(sample.payload)
    if size > messages.MAX_PAYLOAD_BYTES:
        return messages.InvalidMessage("too-large",
                                       f"{size} bytes > {messages.MAX_PAYLOAD_BYTES}")
    enc = sample.encoding
    if enc != zenoh.Encoding.ZENOH_BYTES and str(enc).split(";", 1)[0] not in MSGPACK_MIMES:
        return messages.InvalidMessage("wrong-encoding", str(enc)[:60])
    return None


def receive(svc: Service, kind: str, dim: int | None,
            handler: Callable[[Any, zenoh.Sample], None]) -> Callable:
    """A subscriber callback that decodes and validates, counts what it drops, and keeps
    any exception in `handler` from killing the Zenoh thread.

    A payload too large or of a foreign encoding is dropped before it is copied or decoded.
    A handler drops a message by raising messages.InvalidMessage (e.g. "epoch-out-of-window"):
    counted like a malformed one. Any other exception is counted ("handler-error") and logged
    with its traceback once per (kind, exception type). `kind` "*" (a subscriber on every
    key): each message is counted under the kind its key names.
    """

    def callback(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        k = messages.kind_of_key(key) if kind == "*" else kind
        try:
            problem = payload_problem(sample)
            if problem is not None:
                raise problem
            msg = messages.decode_sample(key, sample.payload.to_bytes(), svc.run, dim)
        except messages.InvalidMessage as err:
            svc.counters.drop(k, err, key)
            return
        except Exception as err:  # never let a payload crash the service
            svc.counters.drop(k, messages.InvalidMessage("undecodable", repr(err)), key)
            return
        try:
            handler(msg, sample)
        except messages.InvalidMessage as err:
            svc.counters.drop(msg.kind, err, key)
            return
        except Exception as exc:
            svc.counters.error(msg.kind, "handler-error", exc, key)
            return
        svc.counters.ok(msg.kind)

    return callback
