"""The settings of the SDP trackers (the `[estimator.sdp]` table of a scenario), apart from
the trackers themselves so that a reader of the table (the MAP tracker's settings, the
schema generator) sees every field and its meaning in one short file."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import msgspec

_M = msgspec.Meta
_guard = threading.local()


class SdpSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Every setting of the SDP trackers (the `[estimator.sdp]` table of a scenario).

    Checked on decode (`msgspec.convert(mapping, SdpSettings)`) and on construction."""

    box_halfwidth: Annotated[float, _M(ge=0.0, description=(
        "target prediction box (17) half-width per axis (m); 0 disables the box"))] = 2.0
    mobile_box_halfwidth: Annotated[float, _M(ge=0.0, description=(
        "mobile prediction box (21) half-width per axis (m); 0 disables the box"))] = 1.0
    iterations: Annotated[int, _M(ge=1, le=20, description=(
        "weighted variants: solves per epoch (unit weights, then (28) at the previous "
        "iterate); the paper uses two"))] = 2
    weight_floor: Annotated[float, _M(gt=0.0, description=(
        "distances below this (m) are clamped in the weights (28)"))] = 0.5
    velocity_smoothing: Annotated[float, _M(gt=0.0, le=1.0, description=(
        "target velocity for the prediction: v_j = a (finite difference) + (1 - a) v_{j-1}; "
        "1 = raw finite difference"))] = 0.5
    joint_relaxation: Annotated[Literal["paper", "psd"], _M(description=(
        "joint variants: 'paper' bounds q = y^T z by (23); 'psd' is one joint PSD block "
        "(tighter, translation invariant)"))] = "paper"
    linear_box: Annotated[bool, _M(description=(
        "add the per-axis linear box a <= y <= b to the RLT rows (19)"))] = True
    trust_radius: Annotated[float, _M(ge=1.0, description=(
        "y_s, t_s <= (rho network radii)^2: keeps the optimal face compact"))] = 10.0
    tiebreak: Annotated[float, _M(ge=0.0, description=(
        "joint variants: weight of the per-block residual bounds in the objective; "
        "0 = one eps for all rows, as (24) prints it"))] = 0.0
    backend: Annotated[Literal["clarabel", "cvxpy"], _M(description=(
        "'clarabel': the problems written directly for clarabel.DefaultSolver; 'cvxpy': "
        "the same problems through cvxpy (cross-check, imported only when chosen)"))] = "clarabel"
    generation_rows: Annotated[int, _M(ge=0, description=(
        "clarabel backend: an emitter heard by more anchors than this is solved by exact "
        "constraint generation (same optimum as the full problem; faster from ~65 anchors "
        "on, measured); 0 = always the full problem"))] = 64
    mobile_fix_gain: Annotated[float, _M(ge=0.0, le=1.0, description=(
        "weight of each SDP fix in a mobile sensor's track, which is dead-reckoned from "
        "its (speed-capped) commands: z = z_pred + g (z_sdp - z_pred); the next box (21) is "
        "centred on z + dT u. 1 = re-centre on the last SDP fix (random-walks), 0 = pure "
        "dead reckoning (a real vehicle's drift is never corrected)"))] = 0.1

    def __post_init__(self) -> None:
        # msgspec checks Meta constraints only on decode: re-decode once (guarded, since
        # decoding calls __post_init__ again) so direct construction is checked too.
        if getattr(_guard, "active", False):
            return
        _guard.active = True
        try:
            msgspec.convert(msgspec.structs.asdict(self), type(self))
        finally:
            _guard.active = False


def sdp_settings(obj: object = None, **overrides: Any) -> SdpSettings:
    """An SdpSettings from an SdpSettings, a mapping, or any object carrying some of its
    field names as attributes (the scenario's EstimatorSpec), plus keyword overrides.
    Unknown attributes are ignored; bad values raise msgspec.ValidationError."""
    if isinstance(obj, SdpSettings):
        return msgspec.structs.replace(obj, **overrides) if overrides else obj
    fields = SdpSettings.__struct_fields__
    raw: dict[str, Any]
    if obj is None:
        raw = {}
    elif isinstance(obj, Mapping):
        raw = dict(obj)
    else:
        raw = {f: getattr(obj, f) for f in fields if hasattr(obj, f)}
    raw.update(overrides)
    return msgspec.convert(raw, SdpSettings)
