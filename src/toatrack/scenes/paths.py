"""Target paths of generated scenes: waypoints with turns, stops, reversals and speed
changes, drawn inside a layout's walkable area (layouts.py), or now and then one of the
paper's shapes (sinusoid, semicircle) where it fits.

A path is a `[target]` table (a dict, as the scenario file holds it). Every point the
target visits during the run is inside the walkable area: the generator checks its
straight segments at a fine step and redraws a waypoint that would leave it.
"""

from __future__ import annotations

import math

import numpy as np

from .layouts import Layout

_STEP = 0.25  # m: the segments are checked at this spacing


def _r(x: float, digits: int = 3) -> float:
    return round(float(x), digits)


def random_point(rng: np.random.Generator, lay: Layout) -> np.ndarray:
    """A uniform point of the walkable area (a box drawn by its area)."""
    areas = np.array([float(np.prod(hi - lo)) for lo, hi in lay.walk])
    lo, hi = lay.walk[int(rng.choice(len(areas), p=areas / areas.sum()))]
    return lo + rng.random(2) * (hi - lo)


def _segment_inside(lay: Layout, a: np.ndarray, b: np.ndarray) -> bool:
    n = max(2, int(math.ceil(float(np.linalg.norm(b - a)) / _STEP)) + 1)
    f = np.linspace(0.0, 1.0, n)[:, None]
    return bool(lay.inside(a[None] + f * (b - a)[None]).all())


def _next_point(rng: np.random.Generator, lay: Layout, here: np.ndarray,
                prev: np.ndarray | None, min_leg: float) -> np.ndarray | None:
    """The next waypoint: a reversal (back towards the previous one, part of the way)
    with probability 0.2, else a point at least `min_leg` away; None if none fits."""
    if prev is not None and rng.random() < 0.2:
        cand = here + rng.uniform(0.3, 1.0) * (prev - here)
        if np.linalg.norm(cand - here) >= 0.5 * min_leg and _segment_inside(lay, here, cand):
            return cand
    for _ in range(40):
        cand = random_point(rng, lay)
        if np.linalg.norm(cand - here) >= min_leg and _segment_inside(lay, here, cand):
            return cand
    return None


def waypoint_path(rng: np.random.Generator, lay: Layout, speed: float, duration: float,
                  pause_range: tuple[float, float]) -> dict:
    """Waypoints until the route (moves and rests) lasts `duration` seconds: each segment
    at `speed` or, one in two, at 0.5-1.5 x it; each waypoint a rest of `pause_range`
    seconds with probability 0.3 (never at the start)."""
    size = max(float(np.max(hi - lo)) for lo, hi in lay.walk)
    min_leg = 0.25 * size
    here = random_point(rng, lay)
    pts, speeds, pauses = [here], [], [0.0]
    t, prev = 0.0, None
    while t < duration and len(pts) < 24:
        nxt = _next_point(rng, lay, here, prev, min_leg)
        if nxt is None:
            break
        v = speed * (rng.uniform(0.5, 1.5) if rng.random() < 0.5 else 1.0)
        t += float(np.linalg.norm(nxt - here)) / v
        rest = rng.uniform(*pause_range) if rng.random() < 0.3 else 0.0
        t += rest
        pts.append(nxt)
        speeds.append(v)
        pauses.append(rest)
        prev, here = here, nxt
    if len(pts) < 2:  # a walkable area too small for a leg: cross it
        lo, hi = lay.walk[0]
        pts = [lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo)]
        speeds, pauses = [speed], [0.0, 0.0]
    wps = [[_r(x) for x in p] for p in pts]
    if lay.heights is not None:
        h = rng.uniform(*lay.heights)
        wps = [w + [_r(h + rng.uniform(-0.15, 0.15))] for w in wps]
    out: dict = {"trajectory": "waypoints", "speed": _r(speed), "waypoints": wps}
    if any(abs(v - speed) > 1e-9 for v in speeds):
        out["speeds"] = [_r(v) for v in speeds]
    if any(p > 0 for p in pauses):
        out["pauses"] = [_r(p, 2) for p in pauses]
    return out


def shape_path(rng: np.random.Generator, lay: Layout, speed: float,
               duration: float) -> dict | None:
    """A sinusoid (slowed down to cross the area in `duration`) or a semicircle inside
    the (single-box) walkable area, or None."""
    if len(lay.walk) != 1 or lay.heights is not None:
        return None
    lo, hi = lay.walk[0]
    size = hi - lo
    if rng.random() < 0.5:
        speed = min(speed, 0.85 * float(size[0]) / duration)
        amp = _r(rng.uniform(0.05, 0.2) * size[1])
        start = [_r(lo[0] + 0.05 * size[0]), _r(lo[1] + 0.5 * size[1])]
        return {"trajectory": "sinusoid", "start": start, "heading": 0.0, "speed": _r(speed),
                "amplitude": amp, "wavelength": _r(rng.uniform(0.3, 0.6) * size[0])}
    c = lo + 0.5 * size
    rad = rng.uniform(0.3, 0.45) * float(size.min())
    a = rng.uniform(0.0, 2 * math.pi)
    start = c + rad * np.array([math.cos(a), math.sin(a)])
    return {"trajectory": "semicircle", "start": [_r(x) for x in start],
            "center": [_r(x) for x in c], "speed": _r(speed)}


def peak_speed(target: dict) -> float:
    """The target's largest speed along its path (for the mobiles' top speed)."""
    v = float(target["speed"])
    if target["trajectory"] == "sinusoid":
        k = 2 * math.pi / float(target["wavelength"])
        return v * math.sqrt(1.0 + (float(target["amplitude"]) * k) ** 2)
    return max([v, *target.get("speeds", [])])
