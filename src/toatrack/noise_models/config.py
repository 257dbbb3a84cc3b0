"""A scenario's noise section to a noise model: the `[noise]` and `[noise.uwb]` tables
decoded, with errors that name the field."""

from __future__ import annotations

from typing import Any, TypeVar

import msgspec

from .interface import NoiseConfigError, NoiseModel
from .paper import PaperNoise
from .uwb import UwbNoise

_S = TypeVar("_S", PaperNoise, UwbNoise)

MODELS = ("paper", "uwb")


def parse_uwb_table(table: dict | None, path: str = "noise.uwb") -> UwbNoise:
    """A `[noise.uwb]` TOML table -> UwbNoise; errors name the field (NoiseConfigError)."""
    return _convert({} if table is None else table, UwbNoise, path)


def parse_paper_table(table: dict, path: str = "noise") -> PaperNoise:
    """The paper keys of `[noise]` (multipath_db, sensing_db, distribution) -> PaperNoise."""
    keys = ("multipath_db", "sensing_db", "distribution")
    return _convert({k: table[k] for k in keys if k in table}, PaperNoise, path)


def _convert(table: dict, cls: type[_S], path: str) -> _S:
    if not isinstance(table, dict):
        raise NoiseConfigError(path, f"must be a table, got {table!r}")
    try:
        return msgspec.convert(table, cls)
    except msgspec.ValidationError as exc:
        why, sep, where = str(exc).rpartition(" - at `$")
        if not sep:
            why, where = str(exc), ""
        field_path = path + where.rstrip("`")
        if "unknown field `" in why:
            name = why.split("unknown field `", 1)[1].split("`", 1)[0]
            field_path, why = f"{field_path}.{name}", "unknown field (a typo?)"
        raise NoiseConfigError(field_path, why) from exc


def noise_model_for(spec: Any) -> NoiseModel:
    """The noise model a scenario's noise section asks for.

    Accepts today's scenario.NoiseSpec (-> paper) and, once scenario.py carries them, a
    `model` attribute ("paper" | "uwb") and a `uwb` attribute (UwbNoise, or its table)."""
    kind = getattr(spec, "model", "paper")
    if kind == "paper":
        return PaperNoise.from_spec(spec)
    if kind == "uwb":
        params = getattr(spec, "uwb", None)
        if isinstance(params, UwbNoise):
            return params
        return parse_uwb_table(params)
    raise NoiseConfigError("noise.model", f"must be one of {', '.join(MODELS)}; got {kind!r}")
