"""Seeded scene generator: scenes nobody tuned for, for the generalization benchmark.

    from toatrack.scenes import FAMILIES, EVAL_SEEDS, generate
    sc = generate("hall3d", EVAL_SEEDS[0])      # a validated Scenario, like load_scenario's
    text = to_toml(sc)                          # the same scene as an editable TOML file

`generate(family, seed)` is a pure function of its arguments: one generator keyed by
(family, seed) draws the layout (layouts.py), the noise (the paper's model, or the UWB link
model with NLOS materials), the target's path (paths.py: turns, stops, reversals, speed
changes), 0-2 mobile sensors in capture or keep-distance mode, and the estimators'
prediction boxes from the speeds. A draw is kept only if the target is observable all
along its path (`observability`: it stays in the walkable area and in the region, and the
anchors' geometry at every epoch has a bounded dilution of precision); else the same
generator draws again, so the result stays deterministic.

Tuning and evaluation seeds are disjoint ranges: tune on TUNING_SEEDS, report on
EVAL_SEEDS. The run seeds inside a scene (its `seed` field, run r uses seed + r) are drawn
above 2000, away from the Kalman baseline's tuning seeds 1000-1009.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..scenario import Scenario, parse_scenario
from .layouts import LAYOUTS, Layout
from .paths import peak_speed, random_point, shape_path, waypoint_path

FAMILIES: tuple[str, ...] = ("open-field", "ring", "sparse", "hall3d", "corridor", "l-room")
TUNING_SEEDS = range(0, 10_000)  # tune on these
EVAL_SEEDS = range(100_000, 110_000)  # report on these (disjoint from TUNING_SEEDS)

# share of scenes with the UWB link model (indoor families mostly), else the paper's
UWB_SHARE = {"open-field": 0.25, "ring": 0.25, "sparse": 0.3, "hall3d": 0.5,
             "corridor": 0.7, "l-room": 0.7}
# the family's size (m) for the paper's distance-domain noise and for UWB rooms
SCALE = {"paper": {"open-field": 50.0, "ring": 50.0, "sparse": 40.0, "hall3d": 45.0,
                   "corridor": 45.0, "l-room": 40.0},
         "uwb": {"open-field": 30.0, "ring": 25.0, "sparse": 20.0, "hall3d": 25.0,
                 "corridor": 25.0, "l-room": 18.0}}
GDOP_LIMIT = {2: 4.0, 3: 8.0}  # observability: the worst epoch's geometric dilution
_ATTEMPTS = 200
_MATERIALS = (  # the UTIL material table (noise_models.DEFAULT_MATERIALS), per-link metres
    {"name": "cardboard", "extra_min": 0.0, "extra_max": 0.0},
    {"name": "plastic", "extra_min": 0.0, "extra_max": 0.08},
    {"name": "wooden-cabinet", "extra_min": 0.0, "extra_max": 0.20},
    {"name": "wooden-shelf", "extra_min": 0.04, "extra_max": 0.41},
    {"name": "metal", "extra_min": 0.19, "extra_max": 0.59, "jitter_std_min": 0.048,
     "jitter_std_max": 0.125, "reflection_probability": 0.007, "reflection_mean": 3.6,
     "reflection_std": 0.25},
    {"name": "metal-blocked", "extra_min": 3.95, "extra_max": 3.95, "jitter_std_min": 0.048,
     "jitter_std_max": 0.125},
)


class SceneError(ValueError):
    """An unknown family, or a seed outside both seed ranges."""


def _r(x: float, digits: int = 3) -> float:
    return round(float(x), digits)


def _rng(family: str, seed: int) -> np.random.Generator:
    code = zlib.crc32(family.encode())
    return np.random.default_rng(np.random.SeedSequence([code, int(seed)]))


# --------------------------------------------------------------------------- draws


def _paper_noise(rng: np.random.Generator) -> dict:
    return {"multipath_db": _r(rng.uniform(12.0, 22.0), 1),
            "sensing_db": _r(rng.uniform(15.0, 30.0), 1), "distribution": "half-normal",
            "emission_time_std": _r(rng.uniform(0.5, 3.0), 2)}


def _uwb_noise(rng: np.random.Generator, family: str) -> dict:
    """The UWB link model: fitted LOS jitter and bias (varied around the fit), NLOS
    episodes of the UTIL materials at a family-dependent rate (walls and corners: more),
    glitches or none; no stale repeats (a stale scene has no PCRB)."""
    walled = family in ("corridor", "l-room")
    p_start = 0.0 if rng.random() < (0.15 if walled else 0.35) else \
        rng.uniform(0.005, 0.03 if walled else 0.015)
    mats = []
    for m in _MATERIALS:
        w = rng.uniform(0.0, 0.3) if m["name"] == "metal-blocked" else rng.uniform(0.2, 2.0)
        mats.append({**m, "weight": _r(w, 2)})
    uwb = {"jitter": "student-t", "jitter_std": _r(rng.uniform(0.025, 0.06), 4),
           "jitter_dof": _r(rng.uniform(5.0, 10.0), 1),
           "bias_std": _r(rng.uniform(0.02, 0.08), 4), "bias_drift_epochs": 0.0,
           "nlos_start_probability": _r(p_start, 4),
           "nlos_mean_epochs": _r(rng.uniform(10.0, 40.0), 1),
           "glitch_rate": 1.9e-5 if rng.random() < 0.5 else 0.0,
           "stale_probability": 0.0, "materials": mats}
    return {"model": "uwb", "emission_time_std": 1.0e-3, "uwb": uwb}


def _mobiles(rng: np.random.Generator, lay: Layout, target: dict, uwb: bool) -> list[dict]:
    """0-2 mobiles deployed in the walkable area away from the target's start, faster
    than the target (capture needs it)."""
    count = int(rng.choice(3, p=[0.25, 0.5, 0.25]))
    start = np.asarray(target.get("start") or target["waypoints"][0], dtype=float)[:2]
    vmax = peak_speed(target)
    size = max(float(np.max(hi - lo)) for lo, hi in lay.walk)
    out = []
    for _ in range(count):
        for _ in range(50):
            p = random_point(rng, lay)
            if np.linalg.norm(p - start) > 0.3 * size:
                break
        pos = [_r(x) for x in p]
        if lay.dimension == 3:
            pos.append(_r(rng.uniform(0.3, 1.5)))
        out.append({"start": pos, "max_speed": _r(max(vmax * rng.uniform(1.5, 2.5),
                                                      0.3 if not uwb else 0.8))})
    return out


def _navigation(rng: np.random.Generator, uwb: bool) -> dict:
    if rng.random() < 0.6:
        law = "intercept" if rng.random() < 0.25 else "cubic"
        return {"law": law, "K": 2.0, "mode": "capture", "capture_radius": 0.5}
    dist = rng.uniform(1.0, 2.5) if uwb else rng.uniform(2.0, 6.0)
    return {"law": "cubic", "K": 2.0, "mode": "keep-distance", "distance": _r(dist, 2),
            "range_gain": 0.5}


def _draw(family: str, seed: int, rng: np.random.Generator) -> tuple[dict, Layout]:
    """One candidate scene document (a dict, as the TOML file holds it) and its layout."""
    uwb = rng.random() < UWB_SHARE[family]
    lay = LAYOUTS[family](rng, SCALE["uwb" if uwb else "paper"][family])
    dt = 0.2 if uwb else 1.0
    epochs = int(rng.integers(100, 181)) if uwb else int(rng.integers(60, 111))
    speed = rng.uniform(0.4, 1.4) if uwb else rng.uniform(0.2, 0.6)
    duration = epochs * dt * rng.uniform(0.8, 1.2)
    target = None
    if family in ("open-field", "ring") and rng.random() < 0.25:
        target = shape_path(rng, lay, speed, epochs * dt)
    if target is None:
        target = waypoint_path(rng, lay, speed, duration,
                               (1.0, 4.0) if uwb else (3.0, 12.0))
    mobiles = _mobiles(rng, lay, target, uwb)
    vmax = peak_speed(target)
    doc: dict = {
        "name": f"{family}-{seed}", "description": "", "seed": int(rng.integers(2000, 2**31)),
        "dimension": lay.dimension, "signal_speed": 299792458.0 if uwb else 1.0,
        "epoch_interval": dt, "epochs": epochs,
        "anchors": {"positions": [[_r(x) for x in a] for a in lay.anchors]},
        "target": target, "mobiles": mobiles,
        "noise": _uwb_noise(rng, family) if uwb else _paper_noise(rng),
        "estimator": {"sdp": {
            "box_halfwidth": _r(min(max(3.0 * vmax * dt + 0.5, 1.0), 3.0), 2),
            "mobile_box_halfwidth": _r(min(max(2.0 * max([m["max_speed"] for m in mobiles],
                                                         default=1.0) * dt, 0.5), 2.0), 2)}},
    }
    if mobiles:
        doc["navigation"] = _navigation(rng, uwb)
    region = lay.region()
    if region is not None:
        doc["region"] = {"lower": region[0], "upper": region[1]}
    doc["description"] = describe(family, doc)
    return doc, lay


def describe(family: str, doc: dict) -> str:
    """One line: what was drawn."""
    n = doc["noise"]
    noise = (f"paper noise {n['multipath_db']:g}/{n['sensing_db']:g} dB" if "multipath_db" in n
             else f"uwb noise (NLOS start {n['uwb']['nlos_start_probability']:g}/epoch)")
    t = doc["target"]
    path = t["trajectory"]
    if path == "waypoints":
        stops = sum(p > 0 for p in t.get("pauses", []))
        path += f" ({len(t['waypoints']) - 1} legs, {stops} stops)"
    mob = doc["mobiles"]
    nav = doc.get("navigation", {})
    mobiles = (f"{len(mob)} mobile(s) {nav.get('mode')}/{nav.get('law')}" if mob
               else "no mobile")
    return (f"generated {family}: {len(doc['anchors']['positions'])} anchors, "
            f"{doc['dimension']}-D, {noise}, {path}, {mobiles}")


# --------------------------------------------------------------------------- checks


@dataclass(frozen=True)
class Observability:
    """Is the target observable all along its path? (`ok`, and the worst numbers)."""

    ok: bool
    worst_gdop: float  # the largest geometric dilution of precision over the epochs
    outside_epochs: int  # epochs with the target outside the walkable area or region
    why: str


def gdop(anchors: np.ndarray, y: np.ndarray) -> float:
    """Geometric dilution of precision of a TOA fix with an unknown emission time:
    sqrt(trace J^-1), J = sum u u^T - (sum u)(sum u)^T / N over the unit vectors u from
    the anchors (unit-variance TOAs); inf where J is singular."""
    d = y[None] - anchors
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    s = u.sum(axis=0)
    j = u.T @ u - np.outer(s, s) / len(u)
    try:
        return float(math.sqrt(np.trace(np.linalg.inv(j))))
    except np.linalg.LinAlgError:
        return math.inf


def observability(sc: Scenario, layout: Layout | None = None) -> Observability:
    """The target's true path against the anchors (GDOP at every epoch, GDOP_LIMIT) and
    against where it may be (the layout's walkable area if given, the scenario's region)."""
    from ..trajectories import Trajectory

    traj = Trajectory(sc.target)
    path = np.array([traj.state(j * sc.epoch_interval)[0] for j in range(sc.epochs)])
    worst = max(gdop(sc.anchors, y) for y in path)
    outside = np.zeros(len(path), dtype=bool)
    if layout is not None:
        outside |= ~layout.inside(path)
    if sc.region is not None:
        outside |= ~np.all((path >= sc.region.lower) & (path <= sc.region.upper), axis=1)
    limit = GDOP_LIMIT[sc.dimension]
    why = []
    if worst > limit:
        why.append(f"GDOP {worst:.2f} > {limit:g}")
    if outside.any():
        why.append(f"{int(outside.sum())} epochs outside the area")
    return Observability(not why, worst, int(outside.sum()), "; ".join(why))


# --------------------------------------------------------------------------- API


def _check(family: str, seed: int) -> None:
    if family not in FAMILIES:
        raise SceneError(f"unknown scene family {family!r}: choose from {', '.join(FAMILIES)}")
    if int(seed) < 0:
        raise SceneError(f"seed must be >= 0, got {seed}")


def scene_document(family: str, seed: int) -> dict:
    """The scene's TOML document (a dict) for (family, seed): deterministic, observable."""
    _check(family, seed)
    rng = _rng(family, seed)
    last = ""
    for _ in range(_ATTEMPTS):
        doc, lay = _draw(family, int(seed), rng)
        obs = observability(parse_scenario(doc, source=f"scenes:{family}:{seed}"), lay)
        if obs.ok:
            return doc
        last = obs.why
    raise SceneError(f"{family} seed {seed}: no observable scene in {_ATTEMPTS} draws "
                     f"(last: {last})")


def generate(family: str, seed: int) -> Scenario:
    """A validated Scenario of `family` for `seed` (see the module docstring)."""
    return parse_scenario(scene_document(family, seed), source=f"scenes:{family}:{seed}")


def _toml_item(value: Any) -> Any:
    """A document value as tomlkit builds it: tables, arrays of tables, and arrays with
    one point (or one number list) per line."""
    import tomlkit

    if isinstance(value, dict):
        t = tomlkit.table()
        for k, v in value.items():
            t.add(k, _toml_item(v))
        return t
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        aot = tomlkit.aot()
        for v in value:
            aot.append(_toml_item(v))
        return aot
    if isinstance(value, list):
        arr = tomlkit.array()
        arr.extend(_toml_item(v) for v in value)
        if value and isinstance(value[0], list):
            arr.multiline(True)
        return arr
    return value


def to_toml(sc: Scenario, family: str | None = None, seed: int | None = None) -> str:
    """The scenario as a TOML file: a header saying where it came from, then its document
    (loading the file gives the same scenario)."""
    import tomlkit

    from .. import __version__

    doc = tomlkit.document()
    doc.add(tomlkit.comment(f"{sc.name}: {sc.description}"))
    if family is not None and seed is not None:
        doc.add(tomlkit.comment(f"generated by `toatrack scenes {family} --seed {seed}` "
                                f"(toatrack {__version__}); edit freely and run it with"))
        doc.add(tomlkit.comment("`toatrack simulate FILE` or `toatrack launch FILE`"))
    for k, v in sc.raw.items():
        doc.add(k, _toml_item(v))
    return tomlkit.dumps(doc)


def main(argv: list[str] | None = None) -> int:
    """`toatrack scenes [FAMILY] [--seed S] [--out FILE]`: list the families, or write a
    generated scene as an editable TOML file (stdout without --out)."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="toatrack scenes", description=main.__doc__)
    ap.add_argument("family", nargs="?", choices=FAMILIES, help="scene family")
    ap.add_argument("--seed", type=int, default=EVAL_SEEDS[0],
                    help=f"scene seed (tuning {TUNING_SEEDS.start}-{TUNING_SEEDS.stop - 1}, "
                         f"evaluation {EVAL_SEEDS.start}-{EVAL_SEEDS.stop - 1})")
    ap.add_argument("--out", type=Path, default=None, help="write the TOML file here")
    args = ap.parse_args(argv)
    if args.family is None:
        for f in FAMILIES:
            print(f"{f:12s} {(LAYOUTS[f].__doc__ or '').splitlines()[0]}")
        return 0
    text = to_toml(generate(args.family, args.seed), args.family, args.seed)
    if args.out is None:
        print(text, end="")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"scene: {args.out}")
    return 0


__all__ = ["EVAL_SEEDS", "FAMILIES", "TUNING_SEEDS", "Observability", "SceneError",
           "describe", "gdop", "generate", "observability", "scene_document", "to_toml"]
