"""Wire messages of the distributed system (design.md §2-§3): key expressions, msgpack
encoding, validation, and a counter for what gets dropped.

Every service decodes through `decode`, which either returns a typed message or raises
`InvalidMessage` with a short machine-readable `reason`; the caller hands that to a
`DropCounter`, which counts it and logs the first occurrence of each (kind, reason) so a
flood of garbage cannot flood the logs. Nothing here imports Zenoh: it is all testable
on bytes.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from . import model

SCHEMA_VERSION = 1
PREFIX = "toatrack"
RUN_ID_RE = re.compile(r"^[A-Za-z0-9-]{1,64}$")
STATUSES = (model.STATUS_OK, model.STATUS_DEGRADED, model.STATUS_PREDICTED)
MODES = ("capture", "keep-distance")
MAX_EPOCH = 2**31  # epochs on the wire are 0 <= epoch < MAX_EPOCH
# a consumer drops (reason "epoch-out-of-window") a message more than this many epochs
# ahead of the one it expects next: one spoofed epoch must not make it loop, or close
# (and estimate) thousands of empty epochs
EPOCH_WINDOW = 64

# message kinds (also the key "kind" used in summary.json `messages`)
EMISSION = "truth"
TOA = "toa"
ESTIMATE = "estimate"
COMMAND = "cmd"
KINDS = (EMISSION, TOA, ESTIMATE, COMMAND)

log = logging.getLogger("toatrack.messages")


class InvalidMessage(ValueError):
    """A payload or key that must be dropped; `reason` is one of a few fixed words."""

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

    def health(self, service: str, ident: str | int) -> str:
        return f"{self.prefix}/health/{service}/{ident}"

    def health_all(self, service: str | None = None) -> str:
        """Every service's health key, or every instance of one service."""
        return f"{self.prefix}/health/" + ("**" if service is None else f"{service}/*")


@dataclass(frozen=True)
class ParsedKey:
    """What a key says: its kind and the entity ids in it."""

    run: str
    kind: str  # truth | toa | estimate | cmd | health
    entity: str = ""  # truth: emitter; toa: receiver; estimate: target; cmd: mobile
    emitter: str = ""  # toa only
    service: str = ""  # health only
    ident: str = ""  # health only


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
        if kind == "health" and len(rest) == 2:
            return ParsedKey(run, kind, service=rest[0], ident=rest[1])
    except ValueError:
        pass
    raise InvalidMessage("bad-key", str(key))


# --------------------------------------------------------------------------- messages


@dataclass
class Emission:
    run: str
    epoch: int
    emitter: str
    t_emit: float
    position: list[float]
    velocity: list[float]
    sent: float = 0.0
    v: int = SCHEMA_VERSION
    kind = EMISSION


@dataclass
class Toa:
    run: str
    epoch: int
    receiver: str
    emitter: str
    toa: float
    receiver_position: list[float] | None
    sent: float = 0.0
    v: int = SCHEMA_VERSION
    kind = TOA

    def sample(self) -> model.ToaSample:
        pos = None if self.receiver_position is None else np.array(self.receiver_position)
        return model.ToaSample(self.receiver, self.emitter, float(self.toa), pos)


@dataclass
class EstimateMsg:
    run: str
    epoch: int
    target: str
    position: list[float]
    velocity: list[float]
    mobiles: dict[str, list[float]]
    estimator: str
    iterations: int
    n_toa: int
    missing: list[str]
    status: str
    solve_s: float
    latency_s: float
    sent: float = 0.0
    detail: str = ""
    v: int = SCHEMA_VERSION
    kind = ESTIMATE

    @classmethod
    def from_estimate(cls, run: str, est: model.Estimate, latency_s: float,
                      sent: float | None = None) -> EstimateMsg:
        return cls(run=run, epoch=int(est.epoch), target=est.target,
                   position=_floats(est.position), velocity=_floats(est.velocity),
                   mobiles={k: _floats(p) for k, p in est.mobiles.items()},
                   estimator=est.estimator, iterations=int(est.iterations),
                   n_toa=int(est.n_toa), missing=sorted(est.missing), status=est.status,
                   solve_s=float(est.solve_s), latency_s=float(latency_s),
                   sent=time.time() if sent is None else sent, detail=est.detail or "")

    def to_estimate(self) -> model.Estimate:
        return model.Estimate(epoch=self.epoch, position=np.array(self.position),
                              velocity=np.array(self.velocity),
                              mobiles={k: np.array(p) for k, p in self.mobiles.items()},
                              estimator=self.estimator, status=self.status,
                              iterations=self.iterations, n_toa=self.n_toa,
                              missing=list(self.missing), solve_s=self.solve_s,
                              target=self.target, detail=self.detail)


@dataclass
class CommandMsg:
    run: str
    epoch: int
    mobile: str
    velocity: list[float]
    speed: float
    heading: float
    mode: str
    range_estimate: float
    sent: float = 0.0
    v: int = SCHEMA_VERSION
    kind = COMMAND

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


Message = Emission | Toa | EstimateMsg | CommandMsg
_CLASSES = {EMISSION: Emission, TOA: Toa, ESTIMATE: EstimateMsg, COMMAND: CommandMsg}


def _floats(x) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).ravel()]


def encode(msg: Message) -> bytes:
    """msgpack map of the message's fields (design.md §3)."""
    d = {k: getattr(msg, k) for k in msg.__dataclass_fields__}
    return msgpack.packb(d, use_bin_type=True)


# --------------------------------------------------------------------------- validation

# field -> type tag; "?" suffix: may be null
_SCHEMAS: dict[str, dict[str, str]] = {
    EMISSION: {"emitter": "emitter", "t_emit": "float", "position": "vec",
               "velocity": "vec"},
    TOA: {"receiver": "receiver", "emitter": "emitter", "toa": "float",
          "receiver_position": "vec?"},
    ESTIMATE: {"target": "target", "position": "vec", "velocity": "vec",
               "mobiles": "vecmap", "estimator": "str", "iterations": "int", "n_toa": "int",
               "missing": "strlist", "status": "status", "solve_s": "float",
               "latency_s": "float"},
    COMMAND: {"mobile": "mobile", "velocity": "vec", "speed": "float", "heading": "float",
              "mode": "mode", "range_estimate": "float"},
}
_OPTIONAL = {ESTIMATE: {"detail": ("str", "")}}


def _is_num(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _check_float(name: str, x) -> float:
    if not _is_num(x):
        raise InvalidMessage("wrong-type", f"{name} must be a number")
    if not math.isfinite(x):
        raise InvalidMessage("not-finite", name)
    return float(x)


def _check_vec(name: str, x, dim: int | None) -> list[float]:
    if not isinstance(x, list | tuple):
        raise InvalidMessage("wrong-type", f"{name} must be a list of numbers")
    if not all(_is_num(v) for v in x):
        raise InvalidMessage("wrong-type", f"{name} must be a list of numbers")
    if (dim is not None and len(x) != dim) or len(x) not in (2, 3):
        raise InvalidMessage("wrong-dimension", f"{name} has {len(x)} components")
    if not all(math.isfinite(v) for v in x):
        raise InvalidMessage("not-finite", name)
    return [float(v) for v in x]


def _check_entity(name: str, x, kinds: tuple[str, ...]) -> str:
    if not isinstance(x, str):
        raise InvalidMessage("wrong-type", f"{name} must be a string")
    try:
        kind, _ = model.parse_entity(x)
    except ValueError:
        kind = ""
    if kind not in kinds:
        raise InvalidMessage("bad-value", f"{name}={x!r}")
    return x


def _check(tag: str, name: str, x, dim: int | None):
    if tag.endswith("?"):
        return None if x is None else _check(tag[:-1], name, x, dim)
    if tag == "float":
        return _check_float(name, x)
    if tag == "int":
        if not isinstance(x, int) or isinstance(x, bool):
            raise InvalidMessage("wrong-type", f"{name} must be an integer")
        return int(x)
    if tag == "str":
        if not isinstance(x, str):
            raise InvalidMessage("wrong-type", f"{name} must be a string")
        return x
    if tag == "vec":
        return _check_vec(name, x, dim)
    if tag == "vecmap":
        if not isinstance(x, dict):
            raise InvalidMessage("wrong-type", f"{name} must be a map")
        return {_check_entity(f"{name} key", k, ("mobile",)): _check_vec(f"{name}[{k}]", v, dim)
                for k, v in x.items()}
    if tag == "strlist":
        if not isinstance(x, list) or not all(isinstance(s, str) for s in x):
            raise InvalidMessage("wrong-type", f"{name} must be a list of strings")
        return list(x)
    if tag == "status":
        if x not in STATUSES:
            raise InvalidMessage("bad-value", f"{name}={x!r}")
        return x
    if tag == "mode":
        if x not in MODES:
            raise InvalidMessage("bad-value", f"{name}={x!r}")
        return x
    kinds = {"emitter": ("target", "mobile"), "receiver": ("anchor", "mobile"),
             "target": ("target",), "mobile": ("mobile",)}[tag]
    return _check_entity(name, x, kinds)


def decode(kind: str, payload: bytes, run: str | None = None,
           dim: int | None = None) -> Message:
    """Bytes -> a validated message of `kind`; raise InvalidMessage on anything wrong.

    run: the receiver's run id (a message of another run is dropped); dim: the scenario's
    dimension (positions of any other length are dropped).
    """
    if kind not in _SCHEMAS:
        raise InvalidMessage("bad-key", f"unknown kind {kind!r}")
    try:
        d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types
        raise InvalidMessage("not-msgpack", type(exc).__name__) from None
    if not isinstance(d, dict):
        raise InvalidMessage("not-a-map", type(d).__name__)
    if "v" not in d:
        raise InvalidMessage("missing-field", "v")
    if d["v"] != SCHEMA_VERSION or isinstance(d["v"], bool):
        raise InvalidMessage("unknown-version", repr(d["v"])[:20])
    fields = {"run": "str", "epoch": "int", "sent": "float", **_SCHEMAS[kind]}
    values: dict[str, Any] = {}
    for name, tag in fields.items():
        if name not in d:
            raise InvalidMessage("missing-field", name)
        values[name] = _check(tag, name, d[name], dim)
    for name, (tag, default) in _OPTIONAL.get(kind, {}).items():
        values[name] = _check(tag, name, d[name], dim) if name in d else default
    if run is not None and values["run"] != run:
        raise InvalidMessage("wrong-run", repr(values["run"])[:40])
    if not 0 <= values["epoch"] < MAX_EPOCH:
        raise InvalidMessage("bad-value", f"epoch not in 0..{MAX_EPOCH - 1}")
    if kind == TOA:
        _check_receiver_position(values["receiver"], values["receiver_position"], dim)
    return _CLASSES[kind](**values)


def _check_receiver_position(receiver: str, pos: list[float] | None, dim: int | None) -> None:
    """An anchor reports its known position (of the run's dimension); a mobile's phi
    carries none (design.md §3)."""
    if receiver.startswith("anchor/"):
        if pos is None:
            raise InvalidMessage("bad-value", f"{receiver} sent no receiver_position")
        if dim is not None and len(pos) != dim:  # _check_vec has caught this already
            raise InvalidMessage("wrong-dimension", "receiver_position")
    elif pos is not None:
        raise InvalidMessage("bad-value", f"{receiver} must send receiver_position null")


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
    if pk.kind not in _SCHEMAS:
        raise InvalidMessage("bad-key", key)
    msg = decode(pk.kind, payload, run, dim)
    own = {EMISSION: "emitter", TOA: "receiver", ESTIMATE: "target", COMMAND: "mobile"}
    if getattr(msg, own[pk.kind]) != pk.entity or (pk.kind == TOA
                                                   and msg.emitter != pk.emitter):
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
    return msgpack.packb(obj, use_bin_type=True, default=_default)


def unpack(data: bytes) -> Any:
    return msgpack.unpackb(bytes(data), raw=False, strict_map_key=False)


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, set | tuple):
        return list(o)
    raise TypeError(f"cannot pack {type(o).__name__}")
