"""Wire messages of the distributed system (design.md §2-§3): key expressions, msgpack
encoding, validation, and a counter for what gets dropped.

Each message is a `msgspec.Struct` written once: its fields, types, constraints and docs
are the schema. msgspec's msgpack decoder checks types, presence, finite numbers, vector
lengths, entity-id patterns, epoch bounds and known values in C; what one field cannot say
(the run's dimension, an anchor Toa carries its position and a mobile one none, a
covariance is symmetric) is `_check`ed after decoding. `decode` returns a typed message or
raises `InvalidMessage` with a short machine-readable `reason` (msgspec's error text, with
the field path, is its `detail`); the caller hands that to a `DropCounter`, which counts it
and logs the first occurrence of each (kind, reason) so a flood of garbage cannot flood the
logs. Nothing here imports Zenoh: it is all testable on bytes.
"""

from __future__ import annotations

import logging
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from itertools import chain
from typing import Annotated, Any, ClassVar, TypeGuard, TypeVar, get_args

import msgspec
import numpy as np
from msgspec import UNSET, Meta, UnsetType

from . import model

SCHEMA_VERSION = 1
PREFIX = "toatrack"
RUN_ID_RE = re.compile(r"^[A-Za-z0-9-]{1,64}$")
MAX_EPOCH = 2**31  # epochs on the wire are 0 <= epoch < MAX_EPOCH
# a consumer drops (reason "epoch-out-of-window") a message more than this many epochs
# ahead of the one it expects next: one spoofed epoch must not make it loop, or close
# (and estimate) thousands of empty epochs
EPOCH_WINDOW = 64
# payloads above this are dropped ("too-large") before decoding (a flood of 5 MB ones cost
# each subscriber ~50 MiB). The largest real message is an Estimate: 12 KB for a 1000-anchor,
# 3-mobile, 3-D run with every anchor missing and every optional field; 67 KB when instead
# every anchor misses 3 of its 4 emitters (fusion lists the pairs in `detail`).
# tests/test_messages.py builds both.
MAX_PAYLOAD_BYTES = 128 * 1024
# a covariance may be asymmetric by this much of its largest entry (rounding in a filter)
COV_SYMMETRY_RTOL = 1e-6

# message kinds (also the key "kind" used in summary.json `messages`)
EMISSION = "truth"
TOA = "toa"
ESTIMATE = "estimate"
COMMAND = "cmd"
STATE = "state"  # fusion's track state (what a restarted fusion resumes from)
KINDS = (EMISSION, TOA, ESTIMATE, COMMAND, STATE)

# the payload's Zenoh encoding: the IANA media type of msgpack (zenoh 1.10 predefines none)
# with a schema suffix naming the message kind (or "health") and the schema version
MSGPACK_MIME = "application/vnd.msgpack"
ENCODINGS = {kind: f"{MSGPACK_MIME};toatrack.{kind}.v{SCHEMA_VERSION}"
             for kind in (*KINDS, "health")}


# every reason a message is dropped with (summary.json `reasons`, the README's list)
REASONS = ("not-msgpack", "not-a-map", "missing-field", "wrong-type", "not-finite",
           "wrong-dimension", "unknown-version", "wrong-run", "bad-value", "bad-key",
           "key-mismatch", "too-large", "wrong-encoding", "epoch-out-of-window",
           "duplicate-id", "handler-error", "record-error",
           "undecodable")  # the last: a bug, never seen

log = logging.getLogger("toatrack.messages")


class InvalidMessage(ValueError):
    """A payload or key that must be dropped; `reason` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


def valid_run_id(run: str) -> bool:
    return bool(RUN_ID_RE.match(run or ""))


# --------------------------------------------------------------------------- keys


class Keys:
    """Key-expression builders for one run (design.md §2)."""

    def __init__(self, run: str):
        if not valid_run_id(run):
            raise ValueError(f"run id must be letters, digits and '-': {run!r}")
        self.run = run
        self.prefix = f"{PREFIX}/{run}"

    def all(self) -> str:
        return f"{self.prefix}/**"

    def truth(self, emitter: str) -> str:  # emitter "target/0" or "mobile/1"
        return f"{self.prefix}/truth/{emitter}"

    def truth_all(self) -> str:
        return f"{self.prefix}/truth/**"

    def toa(self, receiver: str, emitter: str) -> str:
        return f"{self.prefix}/toa/{receiver}/{emitter}"

    def toa_all(self) -> str:
        return f"{self.prefix}/toa/**"

    def estimate(self, target: str = model.TARGET_ID) -> str:
        return f"{self.prefix}/estimate/{target}"

    def estimate_all(self) -> str:
        return f"{self.prefix}/estimate/**"

    def cmd(self, mobile: str) -> str:
        return f"{self.prefix}/cmd/{mobile}"

    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/**"

    def state(self, target: str = model.TARGET_ID) -> str:
        """Fusion's track state of `target` (only fusion publishes there)."""
        return f"{self.prefix}/state/fusion/{target}"

    def state_all(self) -> str:
        return f"{self.prefix}/state/**"

    def health(self, service: str, ident: str | int) -> str:
        return f"{self.prefix}/health/{service}/{ident}"

    def health_all(self, service: str | None = None) -> str:
        """Every service's health key, or every instance of one service."""
        return f"{self.prefix}/health/" + ("**" if service is None else f"{service}/*")


@dataclass(frozen=True)
class ParsedKey:
    """What a key says: its kind and the entity ids in it."""

    run: str
    kind: str  # truth | toa | estimate | cmd | state | health
    entity: str = ""  # truth: emitter; toa: receiver; estimate, state: target; cmd: mobile
    emitter: str = ""  # toa only
    service: str = ""  # health, state (its publisher: "fusion")
    ident: str = ""  # health only


STOPPING = "stopping"  # "<health key>/stopping": the token of a service leaving on purpose


def announced_stop(key: str) -> str | None:
    """"service/ident" of a "<health key>/stopping" announcement (a planned stop), else
    None (any other key, valid or not)."""
    base, _, last = key.rpartition("/")
    if last != STOPPING:
        return None
    try:
        pk = parse_key(base)
    except InvalidMessage:
        return None
    return f"{pk.service}/{pk.ident}" if pk.kind == "health" else None


def _entity(kind: str, index: str) -> str:
    ent = f"{kind}/{index}"
    model.parse_entity(ent)  # raises ValueError
    return ent


def parse_key(key: str) -> ParsedKey:
    """Parse any key of §2; raise InvalidMessage("bad-key") for anything else."""
    parts = str(key).split("/")
    try:
        if len(parts) < 4 or parts[0] != PREFIX or not valid_run_id(parts[1]):
            raise ValueError
        run, kind, rest = parts[1], parts[2], parts[3:]
        if kind == "truth" and len(rest) == 2 and rest[0] in ("target", "mobile"):
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == "toa" and len(rest) == 4 and rest[0] in ("anchor", "mobile"):
            rec, emi = _entity(rest[0], rest[1]), _entity(rest[2], rest[3])
            if rest[2] not in ("target", "mobile") or (rest[0] == "mobile"
                                                        and rest[2] != "target"):
                raise ValueError
            return ParsedKey(run, kind, entity=rec, emitter=emi)
        if kind == "estimate" and len(rest) == 2 and rest[0] == "target":
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == "cmd" and len(rest) == 2 and rest[0] == "mobile":
            return ParsedKey(run, kind, entity=_entity(*rest))
        if kind == STATE and len(rest) == 3 and rest[:2] == ["fusion", "target"]:
            return ParsedKey(run, kind, entity=_entity(*rest[1:]), service=rest[0])
        if kind == "health" and len(rest) == 2:
            return ParsedKey(run, kind, service=rest[0], ident=rest[1])
    except ValueError:
        pass
    raise InvalidMessage("bad-key", str(key))


# --------------------------------------------------------------------------- field types

_FLOAT_MAX = sys.float_info.max
Finite = Annotated[float, Meta(ge=-_FLOAT_MAX, le=_FLOAT_MAX,
                               description="a finite number (NaN and infinities are refused)")]
Vector = Annotated[list[Finite], Meta(
    min_length=2, max_length=3,
    description="m = 2 or 3 finite numbers, m the run's dimension (metres, m/s)")]
Covariance = Annotated[list[Vector], Meta(
    min_length=2, max_length=3,
    description=f"m x m covariance (m^2), row by row: symmetric to {COV_SYMMETRY_RTOL:g} of "
                "its largest entry, non-negative diagonal")]
JointCovariance = Annotated[list[Annotated[list[Finite], Meta(min_length=4, max_length=6)]], Meta(
    min_length=4, max_length=6,
    description="2m x 2m covariance of [position, velocity] (m^2, m^2/s, m^2/s^2), row by "
                f"row: symmetric to {COV_SYMMETRY_RTOL:g} of its largest entry, non-negative "
                "diagonal")]
Count = Annotated[int, Meta(ge=0)]
RunId = Annotated[str, Meta(pattern=RUN_ID_RE.pattern)]
Epoch = Annotated[int, Meta(ge=0, lt=MAX_EPOCH)]
EmitterId = Annotated[str, Meta(pattern=r"^(target|mobile)/[0-9]+$",
                                description='"target/<index>" or "mobile/<index>"')]
ReceiverId = Annotated[str, Meta(pattern=r"^(anchor|mobile)/[0-9]+$",
                                 description='"anchor/<index>" or "mobile/<index>"')]
TargetId = Annotated[str, Meta(pattern=r"^target/[0-9]+$", description='"target/<index>"')]
MobileId = Annotated[str, Meta(pattern=r"^mobile/[0-9]+$", description='"mobile/<index>"')]
Status = model.EstimateStatus
Mode = model.NavigationMode
Sent = Annotated[Finite, Meta(description="the sender's wall clock when it published, "
                                          "seconds since the Unix epoch; required on the "
                                          "wire (0 = never stamped, refused)")]
STATUSES = get_args(Status)
MODES = get_args(Mode)

# --------------------------------------------------------------------------- messages


class _Message(msgspec.Struct, tag_field="v", tag=SCHEMA_VERSION):
    """What every message carries. `v`, the schema version, is msgspec's tag: always
    encoded, and checked (known versions only) when decoding."""

    run: Annotated[RunId, Meta(description="the run id (letters, digits and '-'): a message "
                                           "of another run is dropped")]
    epoch: Annotated[Epoch, Meta(description=f"the epoch, 0 <= epoch < 2^31 (a consumer drops "
                                             f"one more than {EPOCH_WINDOW} ahead of its own)")]

    kind: ClassVar[str]  # the key's kind segment: toatrack/<run>/<kind>/...
    owner: ClassVar[str]  # the body field the key names after the kind

    def _check(self, dim: int | None) -> None:
        """What the field types cannot say: the message is stamped, all its vectors and
        covariances have one length m (the run's dimension `dim` if given), and each
        covariance is symmetric with a non-negative diagonal. Raise InvalidMessage."""
        if self.sent == 0.0:  # type: ignore[attr-defined]
            raise InvalidMessage("missing-field", "sent (absent or 0: never stamped)")
        want = dim
        for name, mapping, matrix in _SHAPED[type(self)]:
            x = getattr(self, name)
            if x is None or x is UNSET:
                continue
            for key, v in (x.items() if mapping else ((None, x),)):
                if want is None:
                    want = len(v)
                if len(v) != want or (matrix and {len(row) for row in v} != {want}):
                    raise InvalidMessage("wrong-dimension", f"{_label(name, key)} is not "
                                                            f"{want}-dimensional")
                if matrix:
                    _check_covariance(_label(name, key), v)


def _label(name: str, key: str | None) -> str:
    return name if key is None else f"{name}[{key}]"


def _shaped_fields(cls: type) -> tuple[tuple[str, bool, bool], ...]:
    """(name, mapping, matrix) of `cls`'s fields typed Vector or Covariance (optional or
    in a map), read from msgspec's view of the types: a new field of those types is checked
    without being listed anywhere."""
    ins = msgspec.inspect

    def bare(t: Any) -> Any:  # without the Meta annotations and the null/absent alternatives
        while True:
            if isinstance(t, ins.Metadata):
                t = t.type
            elif isinstance(t, ins.UnionType):  # X | None (msgspec leaves UNSET out)
                t = next(u for u in t.types if not isinstance(bare(u), ins.NoneType))
            else:
                return t

    def depth(t: Any) -> int:  # 1: Vector, 2: Covariance, 0: anything else
        t = bare(t)
        if isinstance(t, ins.ListType) and (t.min_length, t.max_length) == (2, 3):
            if isinstance(bare(t.item_type), ins.FloatType):
                return 1
            return 2 if depth(t.item_type) == 1 else 0
        return 0

    info = ins.type_info(cls)
    assert isinstance(info, ins.StructType)  # called on the message Structs
    out = []
    for f in info.fields:
        t = bare(f.type)
        mapping = isinstance(t, ins.DictType)
        d = depth(t.value_type if mapping else t)
        if d:
            out.append((f.name, mapping, d == 2))
    return tuple(out)


def _check_covariance(name: str, c: list[list[float]]) -> None:
    tol = COV_SYMMETRY_RTOL * max(map(abs, chain.from_iterable(c)))
    for i, row in enumerate(c):
        if row[i] < 0:
            raise InvalidMessage("bad-value", f"{name}[{i}][{i}] < 0")
        for j in range(i):
            if abs(row[j] - c[j][i]) > tol:
                raise InvalidMessage("bad-value",
                                     f"{name} is not symmetric ([{i}][{j}] != [{j}][{i}])")


class _Unversioned(msgspec.Struct, tag_field="v", tag=0):
    """Never sent. Decoding a kind as a union with this makes msgspec require `v` (a lone
    tagged struct would take a map without it); a `v` of 0 lands here, dropped as
    unknown-version like any other."""


class Emission(_Message):
    """Emission truth (simulation only): where an emitter was when it emitted, and when."""

    emitter: Annotated[EmitterId, Meta(description="who emitted")]
    t_emit: Annotated[Finite, Meta(description="the true emission time (s)")]
    position: Annotated[Vector, Meta(description="the emitter's true position (m)")]
    velocity: Annotated[Vector, Meta(description="the emitter's true velocity (m/s)")]
    sent: Sent = 0.0

    kind: ClassVar[str] = EMISSION
    owner: ClassVar[str] = "emitter"


class Toa(_Message):
    """One time of arrival: `receiver` heard `emitter` at `toa`."""

    receiver: Annotated[ReceiverId, Meta(description="who heard it")]
    emitter: Annotated[EmitterId, Meta(description="who emitted it")]
    toa: Annotated[Finite, Meta(description="the time of arrival (s, in the receivers' "
                                            "common time base)")]
    receiver_position: Annotated[Vector | None, Meta(
        description="an anchor's known position (m); null for a mobile sensor, whose "
                    "position is estimated")]
    sent: Sent = 0.0
    applied: Annotated[int, Meta(ge=-1, lt=MAX_EPOCH, description=(
        "a mobile sensor's phi sample: the epoch of the command whose velocity it moved "
        "with from epoch - 1 to epoch (-1: none, it stood still); absent from an anchor, "
        "or from a mobile that does not say (fusion then judges by the stamps)"))] | \
        UnsetType = UNSET

    kind: ClassVar[str] = TOA
    owner: ClassVar[str] = "receiver"  # then the emitter

    def sample(self) -> model.ToaSample:
        pos = None if self.receiver_position is None else np.array(self.receiver_position)
        return model.ToaSample(self.receiver, self.emitter, float(self.toa), pos)

    def _check(self, dim: int | None) -> None:
        super()._check(dim)
        anchor = self.receiver.startswith("anchor/")
        if anchor and self.receiver_position is None:
            raise InvalidMessage("bad-value", f"{self.receiver} sent no receiver_position")
        if not anchor and self.receiver_position is not None:
            raise InvalidMessage("bad-value", f"{self.receiver} must send receiver_position "
                                              "null")
        if _present(self.applied):
            if anchor:
                raise InvalidMessage("bad-value", f"{self.receiver} is an anchor: it moves "
                                                  "with no command (applied)")
            if self.applied >= self.epoch:
                raise InvalidMessage("bad-value", f"applied {self.applied}: a command for "
                                                  f"epoch {self.epoch} or later moved it there")


def _floats(x: Any) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


def _matrix(x: Any) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(x, dtype=float)]


_T = TypeVar("_T")


def _present(x: _T | None | UnsetType) -> TypeGuard[_T]:
    """An optional field that is there (neither absent nor null)."""
    return x is not None and x is not UNSET


class EstimateMsg(_Message):
    """The fusion centre's estimate of one epoch: the target and every mobile sensor."""

    target: Annotated[TargetId, Meta(description="the target estimated")]
    position: Annotated[Vector, Meta(description="its estimated position (m)")]
    velocity: Annotated[Vector, Meta(description="its estimated velocity (m/s)")]
    mobiles: Annotated[dict[MobileId, Vector], Meta(
        description="each mobile sensor's estimated position (m)")]
    estimator: Annotated[str, Meta(description='the estimator that produced it, e.g. "wmma"')]
    iterations: Annotated[Count, Meta(description="solver iterations (re-weightings)")]
    n_toa: Annotated[Count, Meta(description="TOA samples used")]
    missing: Annotated[list[ReceiverId], Meta(
        description="receivers expected this epoch that sent nothing")]
    status: Annotated[Status, Meta(
        description='"ok"; "degraded": solved without some expected samples; "predicted": '
                    "no usable solve, the estimate is the prediction")]
    solve_s: Annotated[Finite, Meta(description="compute time of this epoch's estimation (s)")]
    latency_s: Annotated[Finite, Meta(
        description="the epoch's first sample received -> published (s)")]
    sent: Sent = 0.0
    detail: Annotated[str, Meta(description="why the status is degraded or predicted")] = ""
    # optional, for trackers that have them: absent (or null) otherwise
    position_cov: Annotated[Covariance | None | UnsetType, Meta(
        description="covariance of the target position")] = UNSET
    mobiles_cov: Annotated[dict[MobileId, Covariance] | UnsetType, Meta(
        description="covariance of each mobile sensor's position")] = UNSET
    sdp_position: Annotated[Vector | None | UnsetType, Meta(
        description="the SDP's prior-free fix of the target (m)")] = UNSET
    sdp_mobiles: Annotated[dict[MobileId, Vector] | UnsetType, Meta(
        description="the SDP's prior-free fix of each mobile sensor (m)")] = UNSET
    rejected: Annotated[dict[str, Count] | UnsetType, Meta(
        description="TOA samples gated out this epoch, by reason")] = UNSET

    kind: ClassVar[str] = ESTIMATE
    owner: ClassVar[str] = "target"

    @classmethod
    def from_estimate(cls, run: str, est: model.Estimate, latency_s: float,
                      sent: float | None = None) -> EstimateMsg:
        return cls(run=run, epoch=int(est.epoch), target=est.target,
                   position=_floats(est.position), velocity=_floats(est.velocity),
                   mobiles={k: _floats(p) for k, p in est.mobiles.items()},
                   estimator=est.estimator, iterations=int(est.iterations),
                   n_toa=int(est.n_toa), missing=sorted(est.missing), status=est.status,
                   solve_s=float(est.solve_s), latency_s=float(latency_s),
                   sent=time.time() if sent is None else sent, detail=est.detail or "",
                   position_cov=(UNSET if est.position_cov is None
                                 else _matrix(est.position_cov)),
                   mobiles_cov={k: _matrix(c) for k, c in est.mobiles_cov.items()} or UNSET,
                   sdp_position=(UNSET if est.sdp_position is None
                                 else _floats(est.sdp_position)),
                   sdp_mobiles={k: _floats(p) for k, p in est.sdp_mobiles.items()} or UNSET,
                   rejected={str(k): int(n) for k, n in est.rejected.items()} or UNSET)

    def to_estimate(self) -> model.Estimate:
        def arrays(d: Any) -> dict[str, np.ndarray]:
            return {k: np.array(v) for k, v in d.items()} if _present(d) else {}

        return model.Estimate(
            epoch=self.epoch, position=np.array(self.position),
            velocity=np.array(self.velocity), mobiles=arrays(self.mobiles),
            estimator=self.estimator, status=self.status, iterations=self.iterations,
            n_toa=self.n_toa, missing=list(self.missing), solve_s=self.solve_s,
            target=self.target, detail=self.detail,
            position_cov=np.array(self.position_cov) if _present(self.position_cov) else None,
            mobiles_cov=arrays(self.mobiles_cov),
            sdp_position=np.array(self.sdp_position) if _present(self.sdp_position) else None,
            sdp_mobiles=arrays(self.sdp_mobiles),
            rejected=dict(self.rejected) if _present(self.rejected) else {})


class CommandMsg(_Message):
    """The navigator's velocity command to one mobile sensor for the coming epoch."""

    mobile: Annotated[MobileId, Meta(description="the mobile sensor commanded")]
    velocity: Annotated[Vector, Meta(description="the commanded velocity (m/s)")]
    speed: Annotated[Finite, Meta(description="its norm (m/s)")]
    heading: Annotated[Finite, Meta(description="its direction in the horizontal plane (rad, "
                                                "counter-clockwise from +x)")]
    mode: Annotated[Mode, Meta(description="the navigation law")]
    range_estimate: Annotated[Finite, Meta(description="estimated range to the target (m)")]
    sent: Sent = 0.0

    kind: ClassVar[str] = COMMAND
    owner: ClassVar[str] = "mobile"

    @classmethod
    def from_command(cls, run: str, epoch: int, cmd: model.VelocityCommand,
                     sent: float | None = None) -> CommandMsg:
        return cls(run=run, epoch=int(epoch), mobile=cmd.mobile, velocity=_floats(cmd.velocity),
                   speed=cmd.speed, heading=cmd.heading, mode=cmd.mode,
                   range_estimate=float(cmd.range_estimate),
                   sent=time.time() if sent is None else sent)

    def to_command(self) -> model.VelocityCommand:
        return model.VelocityCommand(mobile=self.mobile, velocity=np.array(self.velocity),
                                     mode=self.mode, range_estimate=self.range_estimate)


class TrackStateMsg(_Message):
    """Fusion's track of one target after an epoch (estimators/base.py TrackState): what a
    fusion restarted mid-run resumes from. Only fusion publishes it (the access policy),
    on toatrack/<run>/state/fusion/<target>; the run's store serves the newest."""

    target: Annotated[TargetId, Meta(description="the target tracked")]
    estimator: Annotated[str, Meta(description="the estimator whose state it is ('extra' "
                                               "is its own)")]
    position: Annotated[Vector | None, Meta(
        description="the target's position (m); null before the estimator has a track")]
    velocity: Annotated[Vector | None, Meta(description="the target's velocity (m/s)")]
    covariance: Annotated[JointCovariance | None, Meta(
        description="joint covariance of [position, velocity]; null if the estimator "
                    "states none")]
    mobiles: Annotated[dict[MobileId, Vector], Meta(
        description="each mobile sensor's tracked position (m)")]
    mobiles_cov: Annotated[dict[MobileId, Covariance], Meta(
        description="covariance of each mobile sensor's position")]
    sent: Sent = 0.0
    extra: Annotated[dict[str, Any], Meta(
        description="what only that estimator reads (link averages, flagged links, its "
                    "full state...): plain msgpack values")] = msgspec.field(
        default_factory=dict)

    kind: ClassVar[str] = STATE
    owner: ClassVar[str] = "target"

    def _check(self, dim: int | None) -> None:
        super()._check(dim)
        c = self.covariance
        if c is None:
            return
        m = dim if dim is not None else len(self.position) if self.position else len(c) / 2
        want = 2 * m
        if len(c) != want or {len(row) for row in c} != {want}:
            raise InvalidMessage("wrong-dimension", f"covariance is not {want} x {want}")
        _check_covariance("covariance", c)


Message = Emission | Toa | EstimateMsg | CommandMsg | TrackStateMsg
MESSAGE_TYPES: dict[str, type[Message]] = {cls.kind: cls for cls in get_args(Message)}
# (field, a map of them, m x m) of each message's Vector and Covariance fields
_SHAPED: dict[type, tuple[tuple[str, bool, bool], ...]] = {
    cls: _shaped_fields(cls) for cls in MESSAGE_TYPES.values()}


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


# --------------------------------------------------------------------------- validation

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


def kind_of_key(key: str) -> str:
    """The message kind of a key, "other" if it is not one of §2's."""
    try:
        return parse_key(key).kind
    except InvalidMessage:
        return "other"


# --------------------------------------------------------------------------- counting


@dataclass
class DropCounter:
    """Counts messages per kind (received, late, malformed by reason); logs each
    (kind, reason) once, with the key it came on, so garbage never floods the log."""

    service: str = ""
    logger: logging.Logger = field(default=log)
    received: dict[str, int] = field(default_factory=dict)
    late: dict[str, int] = field(default_factory=dict)
    malformed: dict[str, dict[str, int]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _logged: set = field(default_factory=set, repr=False)

    def ok(self, kind: str) -> None:
        with self._lock:
            self.received[kind] = self.received.get(kind, 0) + 1

    def count_late(self, kind: str, n: int = 1) -> None:
        with self._lock:
            self.late[kind] = self.late.get(kind, 0) + n

    def drop(self, kind: str, err: InvalidMessage, key: str = "") -> bool:
        """Count a dropped message; True the first time this (kind, reason) is seen."""
        with self._lock:
            per = self.malformed.setdefault(kind, {})
            per[err.reason] = per.get(err.reason, 0) + 1
            first = (kind, err.reason) not in self._logged
            self._logged.add((kind, err.reason))
        if first:
            self.logger.warning("%sdropped %s message on %s: %s (logged once per reason)",
                                f"{self.service}: " if self.service else "", kind, key, err)
        return first

    def error(self, kind: str, reason: str, exc: BaseException, key: str = "") -> bool:
        """Count a message that could not be handled (`reason` e.g. "handler-error",
        "record-error") as dropped; log it with its traceback once per (kind, exception
        type). True the first time."""
        with self._lock:
            per = self.malformed.setdefault(kind, {})
            per[reason] = per.get(reason, 0) + 1
            tag = (kind, reason, type(exc).__name__)
            first = tag not in self._logged
            self._logged.add(tag)
        if first:
            self.logger.error("%s%s: %s message on %s dropped: %r (logged once per kind and "
                              "exception type)", f"{self.service}: " if self.service else "",
                              reason, kind, key, exc, exc_info=exc)
        return first

    def malformed_total(self, kind: str) -> int:
        with self._lock:
            return sum(self.malformed.get(kind, {}).values())

    def snapshot(self) -> dict:
        """{kind: {received, late, malformed, reasons}} for health replies and summaries."""
        with self._lock:
            kinds = sorted(set(self.received) | set(self.late) | set(self.malformed))
            return {k: {"received": self.received.get(k, 0), "late": self.late.get(k, 0),
                        "malformed": sum(self.malformed.get(k, {}).values()),
                        "reasons": dict(self.malformed.get(k, {}))} for k in kinds}


def pack(obj: Any) -> bytes:
    """msgpack for free-form maps (health replies)."""
    return _ENCODER.encode(obj)


def unpack(data: bytes) -> Any:
    return msgspec.msgpack.decode(data)
