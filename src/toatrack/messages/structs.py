"""The messages themselves: one `msgspec.Struct` per kind (Emission, Toa, EstimateMsg,
CommandMsg, TrackStateMsg), whose fields, types, constraints and docs are the schema, and
each one's `_check` of what a field type cannot say (the run's dimension, an anchor Toa
carries its position and a mobile one none, a covariance is symmetric). The conversions
to and from the model's types live on the Structs; the bytes are the codec's.
"""

from __future__ import annotations

import time
from itertools import chain
from typing import Annotated, Any, ClassVar, TypeGuard, TypeVar, get_args

import msgspec
import numpy as np
from msgspec import UNSET, Meta, UnsetType

from .. import model
from .fields import (
    COMMAND,
    COV_SYMMETRY_RTOL,
    EMISSION,
    EPOCH_WINDOW,
    ESTIMATE,
    MAX_EPOCH,
    SCHEMA_VERSION,
    STATE,
    TOA,
    Count,
    Covariance,
    EmitterId,
    Epoch,
    Finite,
    InvalidMessage,
    JointCovariance,
    MobileId,
    Mode,
    ReceiverId,
    RunId,
    Sent,
    Status,
    TargetId,
    Vector,
)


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
