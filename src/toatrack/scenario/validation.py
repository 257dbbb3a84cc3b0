"""Turning a parsed file into checked sections: msgspec's conversion with its errors
rewritten as a `ScenarioError` that names the field at fault (and, for a bad choice, the
allowed values), the finite-number check TOML needs, and what one field alone cannot say
(lengths against `dimension`, enough anchors, [target] or [[targets]], the [estimator]
table through the registry). Its own module so that the file's Structs stay data and the
loader stays short.
"""

from __future__ import annotations

import copy
import math
import re
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import msgspec
import numpy as np

from .. import estimator_registry
from .sections import RegionSpec, ScenarioFile, Semicircle, TargetSpec, Waypoints


class ScenarioError(ValueError):
    """A scenario file or override is wrong; the message starts with the field's path."""

    def __init__(self, field_path: str, why: str, source: str = ""):
        self.field = field_path
        self.why = why
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field_path}: {why}")


def _dec_hook(tp: type, obj: Any) -> Any:
    if tp is np.ndarray:
        if not isinstance(obj, list) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in obj):
            raise ValueError(f"must be a list of numbers, got {obj!r}")
        return np.array(obj, dtype=float)
    raise NotImplementedError(f"no decoder for {tp}")


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)


def _dotted(path: str) -> str:
    return path[1:] if path.startswith(".") else path


def _convert(obj: Any, tp: Any, prefix: str, source: str) -> Any:
    """msgspec.convert with its error rewritten as a ScenarioError naming the field."""
    try:
        return msgspec.convert(obj, tp, dec_hook=_dec_hook)
    except msgspec.ValidationError as exc:
        m = _AT.match(str(exc))
        msg, path = (m.group("msg"), _dotted(m.group("path") or "")) if m else (str(exc), "")
        full = ".".join(p for p in (prefix, path) if p)
        unknown = re.match(r"Object contains unknown field `(.+)`", msg)
        missing = re.match(r"Object missing required field `(.+)`", msg)
        if unknown:
            full = ".".join(p for p in (full, unknown.group(1)) if p)
            msg = "unknown field (a typo?)"
        elif missing:
            full = ".".join(p for p in (full, missing.group(1)) if p)
            msg = "is required"
        elif msg.startswith(("Invalid enum value", "Invalid value")):
            choices = _choices(tp, path)
            if choices:
                msg = f"{msg}: must be one of {', '.join(map(str, choices))}"
        raise ScenarioError(full or "scenario", _friendly(msg), source) from None


def _friendly(msg: str) -> str:
    msg = msg.replace("Expected `float | null`", "must be a number").replace(
        "Expected `int | null`", "must be an integer")
    msg = msg.replace("Expected `float`", "must be a number").replace(
        "Expected `int`", "must be an integer").replace("Expected `bool`", "must be true or false")
    return msg.replace("Expected `str`", "must be a string").replace(
        "Expected `object`", "must be a table").replace("Expected `array`", "must be a list")


def _choices(tp: Any, path: str) -> list | None:
    """The allowed values of the Literal (or tagged union) at `path` under type `tp`."""
    node = tp
    for part in re.findall(r"[^.\[\]]+", path):
        if part.isdigit():
            args = [a for a in get_args(node) if a is not type(None)]
            node = args[0] if args else node
            continue
        structs = [a for a in (get_args(node) or (node,)) if isinstance(a, type)
                   and issubclass(a, msgspec.Struct)]
        tags = [str(s.__struct_config__.tag) for s in structs if s.__struct_config__.tag]
        if tags and part == structs[0].__struct_config__.tag_field:
            return tags
        hints = {}
        for s in structs:
            hints.update(get_type_hints(s, include_extras=True))
        if part not in hints:
            return None
        node = hints[part]
        while get_origin(node) is Annotated:
            node = get_args(node)[0]
    values: list = []
    for a in (get_args(node) if get_origin(node) is not Literal else (node,)):
        if get_origin(a) is Literal:
            values += list(get_args(a))
    if get_origin(node) is Literal:
        values = list(get_args(node))
    return values or None


def _check_finite(node: Any, path: str, source: str) -> None:
    """Every float of the file is finite (TOML can spell nan and inf)."""
    if isinstance(node, float) and not math.isfinite(node):
        raise ScenarioError(path or "scenario", "must be finite", source)
    if isinstance(node, dict):
        for k, v in node.items():
            _check_finite(v, f"{path}.{k}" if path else str(k), source)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, float) and not math.isfinite(v):
                raise ScenarioError(path, f"must hold finite numbers, got {node!r}", source)
            _check_finite(v, f"{path}[{i}]", source)


def _vec(value: np.ndarray, dim: int, name: str, source: str) -> None:
    if value.shape != (dim,):
        raise ScenarioError(name, f"must be a list of {dim} numbers, got {value.tolist()!r}",
                            source)


def _check_geometry(f: ScenarioFile, source: str) -> None:
    """What one field alone cannot say: lengths against `dimension`, enough anchors."""
    dim = int(f.dimension)
    a = f.anchors
    if len(a.positions) < dim + 1:
        raise ScenarioError("anchors.positions", f"must be a list of at least {dim + 1} points",
                            source)
    for i, p in enumerate(a.positions):
        _vec(p, dim, f"anchors.positions[{i}]", source)
    if any(i >= len(a.positions) for i in a.disabled):
        raise ScenarioError("anchors.disabled",
                            f"must be a list of anchor indices < {len(a.positions)}", source)
    active = len(a.positions) - len(set(a.disabled))
    if active < dim + 1:
        raise ScenarioError("anchors.disabled", f"leaves {active} anchors, need >= {dim + 1}",
                            source)
    for name, t in _target_paths(f, source):
        _check_path(t, dim, name, source)
    for k, m in enumerate(f.mobiles):
        _vec(m.start, dim, f"mobiles[{k}].start", source)
    if f.region is not None:
        _check_region(f.region, dim, source)
    if f.navigation.law == "intercept" and f.navigation.mode != "capture":
        raise ScenarioError("navigation.law", "\"intercept\" is a capture law: it needs "
                            "mode = \"capture\" (keep-distance uses the cubic law)", source)
    n = f.noise
    if n.model == "paper":
        for key in ("multipath_db", "sensing_db"):
            if getattr(n, key) is None:
                raise ScenarioError(f"noise.{key}", "is required (model = \"paper\")", source)
        if n.uwb is not None:
            raise ScenarioError("noise.uwb", "only with model = \"uwb\"", source)
    else:
        for key in ("multipath_db", "sensing_db"):
            if getattr(n, key) is not None:
                raise ScenarioError(f"noise.{key}", f"only with model = \"paper\" (this "
                                    f"scenario's model is {n.model!r})", source)


def _check_waypoint_lists(t: Waypoints, name: str, source: str) -> None:
    """`speeds` has one entry per segment and `pauses` one per waypoint (or none)."""
    n = len(t.waypoints)
    if t.speeds and len(t.speeds) != n - 1:
        raise ScenarioError(f"{name}.speeds", f"must be a list of {n - 1} speeds (one per "
                            f"segment), got {len(t.speeds)}", source)
    if t.pauses and len(t.pauses) != n:
        raise ScenarioError(f"{name}.pauses", f"must be a list of {n} durations (one per "
                            f"waypoint), got {len(t.pauses)}", source)


def _check_region(r: RegionSpec, dim: int, source: str) -> None:
    """Both corners of `dimension` numbers, lower below upper on every axis."""
    _vec(r.lower, dim, "region.lower", source)
    _vec(r.upper, dim, "region.upper", source)
    if not np.all(r.upper > r.lower):
        raise ScenarioError("region.upper", f"must be above region.lower on every axis "
                            f"({r.lower.tolist()} .. {r.upper.tolist()})", source)


def _check_path(t: TargetSpec, dim: int, name: str, source: str) -> None:
    if isinstance(t, Waypoints):
        for i, p in enumerate(t.waypoints):
            _vec(p, dim, f"{name}.waypoints[{i}]", source)
        _check_waypoint_lists(t, name, source)
    else:
        _vec(t.start, dim, f"{name}.start", source)
    if isinstance(t, Semicircle):
        _vec(t.center, dim, f"{name}.center", source)
        if np.linalg.norm((t.start - t.center)[:2]) <= 0:
            raise ScenarioError(f"{name}.center", "must differ from start in x or y (the "
                                "radius in the horizontal plane would be zero)", source)


def _target_paths(f: ScenarioFile, source: str) -> list[tuple[str, TargetSpec]]:
    """[target] or [[targets]] (exactly one of them), each entry's timing checked."""
    w = f.multi.detection.window
    if w is not None and not w[0] < w[1]:
        raise ScenarioError("multi.detection.window", "must be [lo, hi] with lo < hi", source)
    fa = f.multi.detection.false_toas
    if fa[0] > fa[1]:
        raise ScenarioError("multi.detection.false_toas", "must be [min, max], min <= max",
                            source)
    if (f.target is None) == (not f.targets):
        raise ScenarioError("target", "give either [target] or [[targets]]" if f.target is
                            None else "[target] and [[targets]] both given: keep one", source)
    if f.target is not None:
        return [("target", f.target)]
    for k, e in enumerate(f.targets):
        if e.period is not None and abs(e.period / f.epoch_interval
                                        - round(e.period / f.epoch_interval)) > 1e-9:
            raise ScenarioError(f"targets[{k}].period", "must be a whole multiple of "
                                f"epoch_interval ({f.epoch_interval})", source)
        if e.last_epoch is not None and e.last_epoch < e.first_epoch:
            raise ScenarioError(f"targets[{k}].last_epoch", "is before first_epoch", source)
    return [(f"targets[{k}].path", e.path) for k, e in enumerate(f.targets)]


def _estimator_section(f: ScenarioFile, source: str) -> Any:
    """The [estimator] table through the registry's settings Structs (legacy flat keys
    moved to their sub-tables first)."""
    raw = copy.deepcopy(f.estimator)
    for flat, (table, key) in estimator_registry.legacy_keys().items():
        if flat in raw:
            sub = raw.setdefault(table, {})
            if not isinstance(sub, dict):
                continue  # reported by the conversion below
            if key in sub:
                raise ScenarioError(f"estimator.{flat}", f"is also given as "
                                    f"estimator.{table}.{key}: keep one", source)
            sub[key] = raw.pop(flat)
    dim = int(f.dimension)
    raw.setdefault("min_anchors", dim + 2)
    section = _convert(raw, estimator_registry.estimator_section_type(), "estimator", source)
    n = len(f.anchors.positions) - len(set(f.anchors.disabled))
    if section.min_anchors < dim + 1:
        raise ScenarioError("estimator.min_anchors", f"must be >= {dim + 1}, got "
                            f"{section.min_anchors}", source)
    if section.min_anchors > n:
        raise ScenarioError("estimator.min_anchors", f"is {section.min_anchors} but the "
                            f"scenario has only {n} active anchors", source)
    return section

