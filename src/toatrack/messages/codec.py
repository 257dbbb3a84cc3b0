"""Bytes in and out: `encode` a message to msgpack, `decode` (and `decode_sample`, which
also checks the key agrees with the body) bytes back to a validated message or raise
`InvalidMessage` with the README's drop reason (`_reason` maps msgspec's error text to
one), the epoch-window check, and `pack`/`unpack` for the free-form maps of health
replies. Apart from the Structs so that what crosses the wire, and how a bad payload is
named, reads in one place.
"""

from __future__ import annotations

import re
from typing import Any

import msgspec
import numpy as np

from .fields import _FLOAT_MAX, EPOCH_WINDOW, MAX_PAYLOAD_BYTES, InvalidMessage
from .keys import parse_key
from .structs import MESSAGE_TYPES, Message, Toa, _Unversioned


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot pack {type(o).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_default)
_DECODERS = {kind: msgspec.msgpack.Decoder(cls | _Unversioned)
             for kind, cls in MESSAGE_TYPES.items()}


def encode(msg: Message) -> bytes:
    """msgpack map of the message's fields (design.md §3); absent optional fields are
    left out."""
    return _ENCODER.encode(msg)


_AT = re.compile(r" - at `(.*)`$")
_NOT_FINITE = (f"Expected `float` >= {-_FLOAT_MAX!r}", f"Expected `float` <= {_FLOAT_MAX!r}")


def _reason(err: msgspec.ValidationError) -> InvalidMessage:
    """msgspec's validation error -> the README's drop reason, msgspec's text as detail."""
    text = str(err)
    at = _AT.search(text)
    path = at.group(1) if at else "$"
    if path == "$.v":
        reason = "unknown-version"
    elif text.startswith("Object missing required field"):
        reason = "missing-field"
    elif text.startswith(_NOT_FINITE):
        reason = "not-finite"
    elif text.startswith("Expected `array` of length"):
        reason = "wrong-dimension"
    elif path == "$" and text.startswith("Expected `object`"):
        reason = "not-a-map"
    elif re.match(r"Expected `[^`]+`, got `[^`]+`", text):
        reason = "wrong-type"
    else:  # a pattern, an enum value, a bound
        reason = "bad-value"
    return InvalidMessage(reason, text)


def _check_msgpack(payload: bytes) -> None:
    """Raise InvalidMessage("not-msgpack") unless `payload` is exactly one msgpack value."""
    try:
        msgspec.msgpack.decode(payload)
    except (msgspec.DecodeError, RecursionError) as err:
        raise InvalidMessage("not-msgpack", str(err)) from None


def decode(kind: str, payload: bytes, run: str | None = None,
           dim: int | None = None) -> Message:
    """Bytes -> a validated message of `kind`; raise InvalidMessage on anything wrong.

    run: the receiver's run id (a message of another run is dropped); dim: the scenario's
    dimension (positions of any other length are dropped).
    """
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise InvalidMessage("bad-key", f"unknown kind {kind!r}")
    try:
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise InvalidMessage("too-large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
        msg = decoder.decode(payload)
    except msgspec.ValidationError as err:
        # msgspec validates while it parses: garbage that starts like msgpack fails on its
        # first value's type. Malformed bytes are "not-msgpack" first, whatever they start as
        _check_msgpack(payload)
        raise _reason(err) from None
    except (msgspec.DecodeError, TypeError, RecursionError) as err:
        # TypeError: not a bytes-like object; RecursionError: nested deeper than msgspec goes
        raise InvalidMessage("not-msgpack", str(err)) from None
    if isinstance(msg, _Unversioned):
        raise InvalidMessage("unknown-version", "0")
    if run is not None and msg.run != run:
        raise InvalidMessage("wrong-run", repr(msg.run)[:40])
    msg._check(dim)
    return msg


def out_of_window(epoch: int, expected: int, window: int = EPOCH_WINDOW) -> InvalidMessage | None:
    """The error to drop a message with if `epoch` is more than `window` epochs ahead of
    `expected` (the next epoch the consumer expects; 0 before it has seen any)."""
    if epoch > max(expected, 0) + window:
        return InvalidMessage("epoch-out-of-window",
                              f"epoch {epoch} is more than {window} ahead of {expected}")
    return None


def decode_sample(key: str, payload: bytes, run: str, dim: int | None = None) -> Message:
    """Decode a message from its key and payload, checking the key agrees with the body."""
    pk = parse_key(key)
    if pk.run != run:
        raise InvalidMessage("wrong-run", pk.run)
    if pk.kind not in MESSAGE_TYPES:
        raise InvalidMessage("bad-key", key)
    msg = decode(pk.kind, payload, run, dim)
    if getattr(msg, msg.owner) != pk.entity or (isinstance(msg, Toa) and msg.emitter != pk.emitter):
        raise InvalidMessage("key-mismatch", key)
    return msg


def pack(obj: Any) -> bytes:
    """msgpack for free-form maps (health replies)."""
    return _ENCODER.encode(obj)


def unpack(data: bytes) -> Any:
    return msgspec.msgpack.decode(data)
