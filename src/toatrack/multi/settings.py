"""`[multi.tracker]`: the tracker bank's settings (every field documented, with a default)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from ..scenario import Scenario, ScenarioError

_M = msgspec.Meta


class BankSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The tracker bank (toatrack.multi.bank): its roles' settings."""

    associator: Annotated[Literal["gnn", "jpda"], _M(description=(
        "association of the TOAs without an id: \"gnn\" (one assignment per receiver, "
        "the emission offsets integrated out) or \"jpda\" (marginal association "
        "probabilities per receiver, each track takes its most probable TOA above "
        "jpda_min)"))] = "gnn"
    use_labels: Annotated[bool, _M(description=(
        "TOAs that carry a target id go to that target's track; false: every TOA is "
        "treated as anonymous (the id-less tracker on a tagged scenario)"))] = True
    filter: Annotated[str, _M(description=(
        "the single-target estimator run per track (a registry name)"))] = "map"
    gate: Annotated[float, _M(gt=0, description=(
        "a TOA is a candidate of a track when its normal score (prediction and offset "
        "uncertainty included) is within this"))] = 4.0
    prior_inflation: Annotated[float, _M(ge=1, description=(
        "association judges TOAs against the track's prediction with its covariance times "
        "this"))] = 4.0
    prior_floor: Annotated[float, _M(ge=0, description=(
        "and at least this variance per axis (m^2)"))] = 0.25
    offset_passes: Annotated[int, _M(ge=1, le=5, description=(
        "association passes: the offsets are re-estimated from the assigned TOAs between "
        "passes (after the first, each receiver's TOAs are judged given the track's other "
        "receivers' assigned TOAs)"))] = 3
    ambiguity: Annotated[float, _M(gt=0, le=1, description=(
        "a track leaves out its TOA at a receiver where another of its candidates is at "
        "least this likely (likelihood ratio), while it keeps more than keep_rows TOAs; 1 "
        "keeps every assigned TOA"))] = 1.0
    keep_rows: Annotated[int, _M(ge=1, description=(
        "ambiguity: the TOAs a track keeps at least"))] = 6
    jpda_min: Annotated[float, _M(gt=0, le=1, description=(
        "jpda: a track takes its most probable TOA when that probability is at least "
        "this"))] = 0.5
    jpda_max_events: Annotated[int, _M(ge=1, description=(
        "jpda: a cluster with more joint events than this is assigned by gnn"))] = 20000
    evidence: Annotated[Literal["assigned", "mixture"], _M(description=(
        "what a track's existence is updated with: \"assigned\", the TOAs it was "
        "assigned (a receiver without one a missed detection: a track that loses its "
        "TOAs to others, or drifts, goes fast); \"mixture\", all its candidates, each "
        "receiver a mixture (IPDA)"))] = "assigned"
    survival: Annotated[float, _M(gt=0, le=1, description=(
        "probability that a target still exists one epoch later"))] = 0.999
    silence: Annotated[float, _M(ge=0, lt=1, description=(
        "probability that an existing target does not emit in an epoch (a missed "
        "emission, a longer period)"))] = 0.05
    birth_probability: Annotated[float, _M(gt=0, lt=1, description=(
        "prior that a consistent set of unassigned TOAs is a new target (the birth's "
        "existence is updated from it with the set's likelihood ratio)"))] = 1e-3
    confirm: Annotated[float, _M(gt=0, le=1, description=(
        "existence probability at which a track is confirmed (reported)"))] = 0.9
    report: Annotated[float, _M(ge=0, le=1, description=(
        "a confirmed track is reported while its existence probability is at least this"))] = 0.5
    delete: Annotated[float, _M(ge=0, lt=1, description=(
        "existence probability below which a track is deleted"))] = 0.01
    birth_min_fraction: Annotated[float, _M(gt=0, le=1, description=(
        "a birth needs TOAs at this share of the receivers heard (at least "
        "estimator.min_anchors + 1)"))] = 0.75
    birth_gate: Annotated[float, _M(gt=0, description=(
        "birth: normal-score gate of a TOA to a candidate fix"))] = 3.0
    birth_rounds: Annotated[int, _M(ge=1, le=8, description=(
        "birth: rounds of minimal tuples per epoch, each on other base anchors than the "
        "rounds before"))] = 3
    birth_min_evidence: Annotated[float, _M(description=(
        "birth: a candidate's TOAs must be at least e^this times likelier as one emission "
        "than as clutter (log likelihood ratio; with birth_probability 1e-3, 9.2 gives "
        "an existence of 0.9)"))] = 9.2
    birth_scans: Annotated[int, _M(ge=1, le=2, description=(
        "birth: 2, a candidate is born only where a candidate of the previous epoch was "
        "(within birth_speed * dt plus birth_gate standard deviations): the candidates made "
        "of several emitters' TOAs do not recur; 1, born at once"))] = 2
    birth_speed: Annotated[float, _M(ge=0, description=(
        "birth (two scans): the fastest target, m/s"))] = 1.0
    birth_max_refine: Annotated[int, _M(ge=1, description=(
        "birth: candidates refined per round at most (most inliers first)"))] = 64
    birth_max_tuples: Annotated[int, _M(ge=1, description=(
        "birth: at most this many minimal tuples are solved per epoch"))] = 4096
    merge_gate: Annotated[float, _M(gt=0, description=(
        "two tracks closer than this (normalised by their summed covariance) are one: the "
        "younger is deleted"))] = 3.0


def bank_settings(sc: Scenario, **overrides: object) -> BankSettings:
    """The scenario's [multi.tracker] table as BankSettings (errors name the field)."""
    raw = dict(sc.multi.tracker)
    raw.update(overrides)
    try:
        return msgspec.convert(raw, BankSettings)
    except msgspec.ValidationError as exc:
        msg = str(exc)
        path = msg.split("`$.", 1)[1].rstrip("`") if "`$." in msg else ""
        raise ScenarioError("multi.tracker" + (f".{path}" if path else ""), msg,
                            sc.source) from None
