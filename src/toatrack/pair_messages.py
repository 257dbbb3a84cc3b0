"""The TDOA-pair message kinds of a replayed flight (`tdoa`, `pair-estimate`), and its truth.

    toatrack/<run>/tdoa/<target>           TdoaPair      one pair, at its own log time
    toatrack/<run>/pair-estimate/<target>  PairEstimate  fusion's track after each batch
    toatrack/<run>/truth/<target>          Emission      the tag's true position

A pair carries both anchors' surveyed positions (as an anchor's Toa carries its own), so
fusion needs no survey file and discovers the anchors from the stream. Encoded as a
msgpack map with the Zenoh encoding `application/vnd.msgpack;toatrack.<kind>.v1`, schema
version in `v`; JSON Schemas in docs/schemas/<kind>.schema.json (`schema(cls)`). Decoding
refuses what messages.decode refuses (another run, a wrong version, non-finite numbers)
and a pair of an anchor with itself, by the same reasons.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import msgspec
from msgspec import Meta

from . import messages
from .messages import Covariance, Finite, InvalidMessage, RunId, Sent, TargetId, Vector

KIND = "tdoa"
ENCODING = f"{messages.MSGPACK_MIME};toatrack.{KIND}.v{messages.SCHEMA_VERSION}"
ESTIMATE_KIND = "pair-estimate"
ESTIMATE_ENCODING = (f"{messages.MSGPACK_MIME};toatrack.{ESTIMATE_KIND}"
                     f".v{messages.SCHEMA_VERSION}")
AnchorIndex = Annotated[int, Meta(ge=0, lt=256, description="the anchor's id (0-255)")]


class TdoaPair(msgspec.Struct, tag_field="v", tag=messages.SCHEMA_VERSION, kw_only=True):
    """One TDOA pair: target's d = |a_B - x| - |a_A - x| measured at log time t."""

    run: Annotated[RunId, Meta(description="the run id: a message of another run is dropped")]
    seq: Annotated[int, Meta(ge=0, description="the pair's index in the log (ordering, "
                                               "gaps and duplicates)")]
    target: Annotated[TargetId, Meta(description="whose pair")] = "target/0"
    t: Annotated[Finite, Meta(description="the measurement's time on the log's clock (s)")]
    a: AnchorIndex
    b: AnchorIndex
    a_position: Annotated[Vector, Meta(description="anchor A's surveyed position (m)")]
    b_position: Annotated[Vector, Meta(description="anchor B's surveyed position (m)")]
    d: Annotated[Finite, Meta(description="|a_B - x| - |a_A - x| as measured (m)")]
    sent: Sent = 0.0

    kind: ClassVar[str] = KIND

    def check(self) -> None:
        if self.sent == 0.0:
            raise InvalidMessage("missing-field", "sent (absent or 0: never stamped)")
        if self.a == self.b:
            raise InvalidMessage("bad-value", f"anchor {self.a} paired with itself")
        if len(self.a_position) != len(self.b_position):
            raise InvalidMessage("wrong-dimension", "a_position and b_position differ")


class PairEstimate(msgspec.Struct, tag_field="v", tag=messages.SCHEMA_VERSION,
                   kw_only=True):
    """Fusion's track of a replayed flight after one batch of pairs."""

    run: Annotated[RunId, Meta(description="the run id: a message of another run is dropped")]
    seq: Annotated[int, Meta(ge=0, description="the estimate's index in the run")]
    target: Annotated[TargetId, Meta(description="whose track")] = "target/0"
    t: Annotated[Finite, Meta(description="the batch's last pair's log time (s)")]
    position: Annotated[Vector, Meta(description="the tag's estimated position (m)")]
    velocity: Annotated[Vector, Meta(description="its estimated velocity (m/s)")]
    covariance: Annotated[Covariance, Meta(description="the position's covariance (m^2)")]
    pair_sent: Annotated[Finite, Meta(description=(
        "the `sent` stamp of the pair whose arrival closed the batch (the next batch's "
        "first; at the end of the stream, the last): the estimate's latency starts there"))]
    sent: Sent = 0.0

    kind: ClassVar[str] = ESTIMATE_KIND

    def check(self) -> None:
        if self.sent == 0.0:
            raise InvalidMessage("missing-field", "sent (absent or 0: never stamped)")
        m = len(self.position)
        if len(self.velocity) != m or len(self.covariance) != m or any(
                len(r) != m for r in self.covariance):
            raise InvalidMessage("wrong-dimension", "position, velocity and covariance differ")


class _Unversioned(msgspec.Struct, tag_field="v", tag=0):
    """Never sent: makes msgspec require `v` (see messages._Unversioned)."""


_ENC = msgspec.msgpack.Encoder()
_DEC = msgspec.msgpack.Decoder(TdoaPair | _Unversioned)
_DEC_ESTIMATE = msgspec.msgpack.Decoder(PairEstimate | _Unversioned)


def encode(msg: TdoaPair | PairEstimate) -> bytes:
    return _ENC.encode(msg)


def decode(payload: bytes, run: str | None = None) -> TdoaPair:
    """Bytes -> a checked TdoaPair; InvalidMessage (a messages.REASONS reason) otherwise."""
    msg = _decode(_DEC, payload, run)
    assert isinstance(msg, TdoaPair)
    return msg


def decode_estimate(payload: bytes, run: str | None = None) -> PairEstimate:
    """Bytes -> a checked PairEstimate; InvalidMessage otherwise."""
    msg = _decode(_DEC_ESTIMATE, payload, run)
    assert isinstance(msg, PairEstimate)
    return msg


def _decode(dec: msgspec.msgpack.Decoder, payload: bytes, run: str | None
            ) -> TdoaPair | PairEstimate:
    if len(payload) > messages.MAX_PAYLOAD_BYTES:
        raise InvalidMessage("too-large", f"{len(payload)} bytes")
    try:
        msg = dec.decode(payload)
    except msgspec.ValidationError as err:
        messages._check_msgpack(payload)
        raise messages._reason(err) from None
    except (msgspec.DecodeError, TypeError, RecursionError) as err:
        raise InvalidMessage("not-msgpack", str(err)) from None
    if isinstance(msg, _Unversioned):
        raise InvalidMessage("unknown-version", "0")
    if run is not None and msg.run != run:
        raise InvalidMessage("wrong-run", repr(msg.run)[:40])
    msg.check()
    return msg


def key(run: str, target: str = "target/0") -> str:
    return f"{messages.PREFIX}/{run}/{KIND}/{target}"


def estimate_key(run: str, target: str = "target/0") -> str:
    return f"{messages.PREFIX}/{run}/{ESTIMATE_KIND}/{target}"


def schema(cls: type = TdoaPair) -> dict:
    """The JSON Schema of a message (docs/schemas/<kind>.schema.json)."""
    kind = KIND if cls is TdoaPair else ESTIMATE_KIND
    enc = ENCODING if cls is TdoaPair else ESTIMATE_ENCODING
    _, comps = msgspec.json.schema_components([cls])
    body = dict(comps[cls.__name__])
    props = {n: dict(p) for n, p in body.pop("properties").items()}
    props["v"]["description"] = "the schema version (an unknown one is dropped)"
    props["sent"].pop("default", None)
    props["sent"]["not"] = {"const": 0}
    wire = set(body.pop("required")) | {"sent"}
    required = [n for n in props if n in wire]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": f"{kind}.schema.json",
            "title": f"toatrack {cls.__name__} message, schema v{messages.SCHEMA_VERSION}",
            "description": (f"{body.pop('description')} Published as a msgpack map on "
                            f"toatrack/<run>/{kind}/<target>, Zenoh encoding {enc!r}. "
                            "Fields not listed are ignored."),
            **{k: v for k, v in body.items() if k != "title"},
            "properties": props, "required": required}
