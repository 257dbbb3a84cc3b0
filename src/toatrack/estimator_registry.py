"""The estimator registry: the one place that knows which estimators exist.

It sits below everything that reads it (the scenario loader validates `[estimator]` with
it) and imports no estimator: each estimator imports it and declares itself, and the
registry finds them by name, as it finds plug-ins (estimators/registry.py adds `make`
and `resolved`, which build one for a scenario, and re-exports these names).

Each estimator declares itself once, in its own module, as an `EstimatorInfo` in a
module-level list `ESTIMATORS`: its name, a one-line summary, a factory, its settings
Struct and the scenario sub-table that holds them (`[estimator.<table>]`, shared by the
variants of one family), whether it uses phi (the mobiles' TOAs of the target), whether
it is stochastic, its plot colour and rank, and an optional scenario hook (values fixed
once per study, such as the Kalman baseline's tuned process noise). Everything else (the
scenario loader, `simulate --estimators`, fusion's `--estimator`, plots, the PCRB choice,
the README table) reads the registry.

Built-in estimators are the modules of the package `toatrack.estimators` that define
`ESTIMATORS` (found by that name, not imported here); another
installed package adds its own through the entry-point group `toatrack.estimators`
(each entry point loads an EstimatorInfo, a list of them, or a module with `ESTIMATORS`):

    [project.entry-points."toatrack.estimators"]
    mine = "my_package.my_estimator"
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import pkgutil
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Annotated, Any

import msgspec

ENTRY_POINT_GROUP = "toatrack.estimators"
BUILTIN_PACKAGE = "toatrack.estimators"  # its modules with ESTIMATORS are the built-ins
log = logging.getLogger("toatrack.estimators")


@dataclass(frozen=True)
class EstimatorInfo:
    """What an estimator declares about itself (see the module docstring)."""

    name: str  # what --estimators / --estimator take, e.g. "wmma"
    summary: str  # one line: what it computes each epoch
    factory: Callable[[Any], Any]  # estimators.TrackerSetup -> estimators.Estimator
    # (setup.settings is its table's Struct; the types are the estimators', above this)
    table: str | None = None  # settings sub-table [estimator.<table>]
    settings: type | None = None  # msgspec.Struct of that table, every field defaulted
    uses_phi: bool = False  # uses the mobiles' TOAs of the target (the PCRB adds them)
    stochastic: bool = False  # draws random numbers (from reset(seed) and the epoch)
    color: str = "tab:purple"  # matplotlib colour in figures
    rank: int = 100  # order in tables and figures; the lowest of the default study is
    # the default of `launch` and fusion
    default_study: bool = True  # in `simulate`'s default --estimators list
    resolve: Callable[[Any], dict[str, Any]] | None = None  # scenario hook: a Scenario ->
    # values to fix in its table before a study (the same for every Monte Carlo worker)
    legacy_keys: Mapping[str, str] = field(default_factory=dict)  # flat [estimator] key of
    # the first release -> field of its table
    noise_free_tolerance_m: float | None = None  # contract tests: position error allowed
    # with noise off (None: exactness not claimed)


_lock = threading.RLock()
_registry: dict[str, EstimatorInfo] = {}
_loaded = False
_section_type: type | None = None


def register(info: EstimatorInfo) -> EstimatorInfo:
    """Add an estimator (a later entry of the same name replaces an earlier one, with a
    warning). Entries sharing a table must share its settings Struct."""
    global _section_type
    if not isinstance(info, EstimatorInfo):
        raise TypeError(f"not an EstimatorInfo: {info!r}")
    with _lock:
        for other in _registry.values():
            if (info.table is not None and other.table == info.table
                    and other.settings is not info.settings and other.name != info.name):
                raise ValueError(f"estimator {info.name!r}: table [estimator.{info.table}] "
                                 f"is {other.name!r}'s with another settings type")
        if info.name in _registry and _registry[info.name] is not info:
            log.warning("estimator %r registered again: the later entry wins", info.name)
        _registry[info.name] = info
        _section_type = None
    return info


def _register_all(obj: Any, origin: str) -> None:
    if isinstance(obj, EstimatorInfo):
        register(obj)
    elif isinstance(obj, list | tuple):
        for item in obj:
            _register_all(item, origin)
    elif hasattr(obj, "ESTIMATORS"):
        _register_all(obj.ESTIMATORS, origin)
    else:
        raise TypeError(f"{origin}: not an EstimatorInfo, a list of them, or a module "
                        "with ESTIMATORS")


def _load() -> None:
    global _loaded
    with _lock:
        if _loaded:
            return
        _loaded = True
        spec = importlib.util.find_spec(BUILTIN_PACKAGE)
        where = [] if spec is None else list(spec.submodule_search_locations or [])
        for mod in pkgutil.iter_modules(where):
            module = importlib.import_module(f"{BUILTIN_PACKAGE}.{mod.name}")
            if hasattr(module, "ESTIMATORS"):
                _register_all(module, module.__name__)
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                _register_all(ep.load(), f"entry point {ep.name} ({ep.value})")
            except Exception as exc:  # a broken plug-in must not take the CLI down
                log.warning("estimator plug-in %s (%s) not loaded: %s", ep.name, ep.value, exc)


def infos() -> list[EstimatorInfo]:
    """Every registered estimator, by rank then name."""
    _load()
    with _lock:
        return sorted(_registry.values(), key=lambda i: (i.rank, i.name))


def names() -> list[str]:
    return [i.name for i in infos()]


def get(name: str) -> EstimatorInfo:
    """The entry of `name`; ValueError naming the choices if there is none."""
    _load()
    with _lock:
        info = _registry.get(name)
    if info is None:
        raise ValueError(f"unknown estimator {name!r}; choose from {', '.join(names())}")
    return info


def default_study() -> list[str]:
    return [i.name for i in infos() if i.default_study]


def default_name() -> str:
    """The default estimator of `toatrack launch` and fusion: the first of the default
    study."""
    return default_study()[0]


def legacy_keys() -> dict[str, tuple[str, str]]:
    """flat [estimator] key -> (table, field) over every registered estimator."""
    out: dict[str, tuple[str, str]] = {}
    for info in infos():
        for flat, key in info.legacy_keys.items():
            if info.table is not None:
                out[flat] = (info.table, key)
    return out


def estimator_section_type() -> type:
    """The Struct of the [estimator] table: `min_anchors` and one field per settings
    table of the registry (each defaulting to that Struct's defaults)."""
    global _section_type
    infos()
    with _lock:
        if _section_type is None:
            tables: dict[str, type] = {}
            for info in sorted(_registry.values(), key=lambda i: (i.rank, i.name)):
                if info.table is not None and info.settings is not None:
                    tables.setdefault(info.table, info.settings)
            fields: list[tuple] = [("min_anchors", Annotated[int, msgspec.Meta(
                ge=1, description="fewer anchor samples of an emitter in an epoch: it is "
                "only predicted (default: dimension + 2)")])]
            fields += [(t, s, msgspec.field(default_factory=s)) for t, s in tables.items()]
            _section_type = msgspec.defstruct(
                "EstimatorSection", fields, frozen=True, forbid_unknown_fields=True,
                kw_only=True, module=__name__)
        return _section_type

